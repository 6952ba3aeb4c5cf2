"""Labelling a subset of the pool with the PSV engine on Dask, and what the run reports.

:func:`label_pool` runs :func:`~step_viability.dataset.labelling.label_condition` through
:func:`~step_viability.compute.executor.map_to_parquet` (shards, resume, retries, failure rows,
progress bar), then splits the consolidated rows in two files: the labels without
``wall_time_s`` (deterministic, byte-identical across reruns and interruptions) and the
timing (``condition_id``, ``wall_time_s``), which is not.
"""

from __future__ import annotations

import functools
import os
from collections import Counter
from collections.abc import Collection, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
from matplotlib.figure import Figure

import step_viability
from step_viability.compute.executor import MapSummary, Quota, map_to_parquet
from step_viability.compute.params import ComputeParams
from step_viability.compute.shards import fingerprint_of
from step_viability.dataset.grid import GridParams
from step_viability.dataset.labelling import (
    condition_item,
    failure_row,
    label_condition,
    library_condition,
    library_failure_row,
    library_reference,
)
from step_viability.dataset.pool import pool_states
from step_viability.dataset.schema import (
    ID_COLUMN,
    LABELS_SCHEMA,
    LIBRARY_SCHEMA,
    RESULT_SCHEMA,
    TIMING_SCHEMA,
)
from step_viability.dataset.selection import border_bins
from step_viability.digest import files_sha256
from step_viability.psv.backend import resolve_backend
from step_viability.psv.outcome import CAUSES
from step_viability.psv.params import PSVParams, cold_search
from step_viability.stats import clopper_pearson, inverse_sampling_interval
from step_viability.workspace import row_groups, write_batches, write_table

PAPER_STABLE_FRACTION = 0.444
# Bump when label_condition changes what a row means: old shards are then discarded.
LABEL_TASK_VERSION = 2
SUMMARY_COLUMNS = ("condition_id", "status", "label", "cause", "error")


CLASS_STATUSES = ("stable", "unstable")
STATUSES = (*CLASS_STATUSES, "failed")


@dataclass(frozen=True)
class LabelRun:
    """A finished labelling run: the executor's summary, the two files written, and the
    class whose quota stopped a sequential run (``None``: every condition was labelled)."""

    summary: MapSummary
    labels_path: Path
    timing_path: Path
    stopping_class: str | None = None


def solver_source_digest() -> str:
    """SHA-256 of the source of the code that computes a label: the ``psv`` and ``robot``
    packages, the labelling task module and the grid (condition ids index it). Any edit
    there invalidates old shards."""
    package = Path(step_viability.__file__).parent
    files = sorted([*(package / "psv").glob("*.py"), *(package / "robot").glob("*.py"),
                    package / "dataset" / "labelling.py", package / "dataset" / "grid.py"])
    return files_sha256((path.relative_to(package).as_posix(), path) for path in files)


def label_fingerprint(psv: PSVParams, grid: GridParams, backend: str,
                      library_digest: str | None = None) -> str:
    """What gives a label row its meaning: the solver settings and backend (with the C
    flags), the grid (condition ids index it), the task version, the solver's source and the
    warm-start library's content (its SHA-256). Filters and the subset do not: a row stays
    valid when they change."""
    return fingerprint_of(psv, grid, {"label_task_version": LABEL_TASK_VERSION,
                                      "source": solver_source_digest(), "backend": backend,
                                      "cflags": os.environ.get("STEP_VIABILITY_CFLAGS", ""),
                                      "library": library_digest})


def _items(pool: pa.Table, condition_ids: np.ndarray) -> list[dict[str, Any]]:
    """The tasks' items of the pool rows ``condition_ids``, in that order."""
    positions = pc.index_in(pa.array(condition_ids, pa.int64()), pool["condition_id"])
    if positions.null_count:
        raise ValueError("some condition ids are not in the pool")
    rows = pool.take(positions)
    return [condition_item(int(i), s) for i, s in
            zip(rows["condition_id"].to_numpy(), pool_states(rows), strict=True)]


def build_plan_library(pool: pa.Table, condition_ids: np.ndarray, psv: PSVParams,
                       grid: GridParams, compute: ComputeParams, shard_dir: Path,
                       library_path: Path, progress: bool = True) -> None:
    """Label the library states ``condition_ids`` with the cold search (no library) on Dask,
    resumably, and write every outcome with the plan a library keeps of it (a certificate
    on the default mesh: ``psv.search.library_plan``) to ``library_path``
    (``LIBRARY_SCHEMA``, sorted by condition id; see ``psv/library.py``). No ids (no
    ``psv.warm_start_library``): an empty library. A task
    that kept raising stops the stage instead of leaving a gap in the library (a rerun
    retries it; the finished rows resume from the shards)."""
    if not len(condition_ids):
        write_table(LIBRARY_SCHEMA.empty_table(), library_path)
        shard_dir.mkdir(parents=True, exist_ok=True)
        return
    backend = resolve_backend()
    consolidated = shard_dir.parent / "consolidated.parquet"
    cold = cold_search(psv)
    map_to_parquet(
        functools.partial(library_condition, settings_json=cold.model_dump_json(),
                          backend=backend), _items(pool, condition_ids),
        schema=LIBRARY_SCHEMA, failure_row=library_failure_row, shard_dir=shard_dir,
        output_path=consolidated, fingerprint=label_fingerprint(cold, grid, backend),
        settings=compute, progress=progress, description="library")
    table = pq.read_table(consolidated)
    raised = [i for i, e in zip(table[ID_COLUMN].to_pylist(), table["error"].to_pylist(),
                                strict=True) if e is not None]
    if raised:
        raise RuntimeError(f"{len(raised)} library tasks kept raising (condition ids "
                           f"{raised[:5]}…): run the stage again, it retries them")
    write_table(table.sort_by(ID_COLUMN), library_path, LIBRARY_SCHEMA)
    consolidated.unlink()


def library_report(library_path: Path) -> dict[str, Any]:
    """How many library states were drawn, their outcomes, and how many certified plans
    (``n_plans``: the certificates on the default mesh) the library holds."""
    table = pq.read_table(library_path, columns=["status", "plan"])
    statuses = Counter(table["status"].to_pylist())
    with_plan = Counter(status for status, plan in zip(table["status"].to_pylist(),
                                                       table["plan"].is_valid().to_pylist(),
                                                       strict=True) if plan)
    return {"n_drawn": len(table), "n_plans": with_plan["stable"],
            "counts": {name: statuses.get(name, 0) for name in STATUSES}}


def balance_class(row: Mapping[str, Any], unstable_causes: Collection[str]) -> str | None:
    """The class of a label row that a sequential run counts: ``stable``; ``unstable`` for
    an unstable row whose cause is one of ``unstable_causes`` (``dataset.balance``); None
    for the others (failed rows, and unstable rows of another cause)."""
    if row["status"] == "stable":
        return "stable"
    if row["status"] == "unstable" and row["cause"] in unstable_causes:
        return "unstable"
    return None


def label_pool(pool: pa.Table, condition_ids: np.ndarray, psv: PSVParams, grid: GridParams,
               compute: ComputeParams, shard_dir: Path, labels_path: Path, timing_path: Path,
               progress: bool = True, stop_at_n_per_class: int | None = None,
               library_path: Path | None = None,
               unstable_causes: Collection[str] = CAUSES) -> LabelRun:
    """Label the pool rows ``condition_ids`` and write ``labels_path`` (``LABELS_SCHEMA``,
    sorted by condition id) and ``timing_path`` (``TIMING_SCHEMA``).

    With ``stop_at_n_per_class`` the conditions are labelled in the given order and only the
    shortest prefix holding that many stable rows and unstable rows of ``unstable_causes``
    (:func:`balance_class`) is written (see ``map_to_parquet``'s quota): a sequential
    uniform sample when the order is a uniform draw's
    (:func:`~step_viability.dataset.selection.label_subset`).

    ``library_path`` (a ``build_plan_library`` file) gives the search its warm-start
    library; it is required when ``psv.warm_start_library`` is set (read and checked here,
    before any work), and ignored otherwise."""
    if psv.uses_library and library_path is None:
        raise ValueError("psv.warm_start_library is set: label_pool needs the library file")
    library = library_reference(psv, library_path) if library_path is not None else None
    consolidated = shard_dir.parent / "consolidated.parquet"
    backend = resolve_backend()  # decided once here, so every worker uses the same one
    summary = map_to_parquet(
        functools.partial(label_condition, settings_json=psv.model_dump_json(),
                          backend=backend, library=library), _items(pool, condition_ids),
        schema=RESULT_SCHEMA, failure_row=failure_row, shard_dir=shard_dir,
        output_path=consolidated,
        fingerprint=label_fingerprint(psv, grid, backend,
                                      None if library is None else library[1]),
        settings=compute,
        progress=progress, description="label",
        quota=None if stop_at_n_per_class is None else Quota(
            dict.fromkeys(CLASS_STATUSES, stop_at_n_per_class), columns=("status", "cause"),
            classify=functools.partial(balance_class,
                                       unstable_causes=frozenset(unstable_causes))),
    )
    write_batches(row_groups(consolidated, LABELS_SCHEMA.names), LABELS_SCHEMA, labels_path)
    write_table(pq.read_table(consolidated, columns=TIMING_SCHEMA.names), timing_path)
    consolidated.unlink()
    return LabelRun(summary=summary, labels_path=labels_path, timing_path=timing_path,
                    stopping_class=summary.stopped_by)


def label_report(labels_path: Path, pool: pa.Table, sampling: str, variable: str,
                 value_range: tuple[float, float], bins: int,
                 stopping_class: str | None = None,
                 unstable_causes: Collection[str] = CAUSES) -> dict[str, Any]:
    """Deterministic figures of a labelled sample: how it was drawn (``sampling``:
    ``uniform``, ``border`` or ``whole pool``) from a pool of how many conditions, counts per
    status, the stable fraction of the decided rows with its exact 95% interval (an estimate
    of the pool's when the sample is uniform or the whole pool) against the paper's 44.4%,
    each cause's count and share of the decided rows (with its Clopper–Pearson 95%
    interval) and whether the balanced table holds it (``unstable_causes``), the stable
    fraction in each border bin of ``variable``, the reasons of the outcomes, and the failed
    rows with their errors.

    ``stopping_class`` names the class whose quota stopped a sequential sample
    (``LabelRun.stopping_class``): the decided rows are then an inverse sample of that
    class, and the interval is :func:`~step_viability.stats.inverse_sampling_interval`'s
    (mapped to the stable fraction) instead of Clopper–Pearson's (see
    :func:`stable_fraction_interval`)."""
    labels = pq.read_table(labels_path, columns=[*SUMMARY_COLUMNS, "reason"])
    status = np.array(labels["status"].to_pylist(), dtype=object)
    cause = np.array(labels["cause"].to_pylist(), dtype=object)
    counts = {name: int((status == name).sum()) for name in STATUSES}
    decided = counts["stable"] + counts["unstable"]
    causes = {}
    for name in CAUSES:
        k = int(((status == "unstable") & (cause == name)).sum())
        causes[name] = {"n": k, "share_of_decided": k / decided if decided else None,
                        "share_ci95": clopper_pearson(k, decided),
                        "balanced": name in unstable_causes}
    eligible = sum(c["n"] for c in causes.values() if c["balanced"])
    by_id = dict(zip(pool["condition_id"].to_pylist(), pool[variable].to_pylist(), strict=True))
    values = np.array([by_id[i] for i in labels["condition_id"].to_pylist()])
    border = border_bins(values, value_range, bins)
    edges = np.linspace(*value_range, bins + 1)
    per_bin = []
    for b in range(bins):
        in_bin = border == b
        n_stable = int((in_bin & (status == "stable")).sum())
        n_decided = int((in_bin & (status != "failed")).sum())
        per_bin.append({"range": [float(edges[b]), float(edges[b + 1])],
                        "n_labelled": n_decided, "n_stable": n_stable,
                        "stable_fraction": n_stable / n_decided if n_decided else None})
    failed = [(i, e) for i, s, e in zip(labels["condition_id"].to_pylist(), status,
                                         labels["error"].to_pylist(), strict=True)
              if s == "failed"]
    return {
        "sampling": sampling,
        "n_pool": len(pool),
        "n_labelled": len(labels),
        "counts": counts,
        "stable_fraction": counts["stable"] / decided if decided else None,
        "stable_fraction_ci95": stable_fraction_interval(counts, stopping_class, eligible),
        "stopping_class": stopping_class,
        "causes": causes,
        "paper_stable_fraction": PAPER_STABLE_FRACTION,
        "reasons": dict(sorted(Counter(r or "task error" for r in
                                       labels["reason"].to_pylist()).items())),
        "stable_fraction_by_border_bin": {"variable": variable, "bins": per_bin},
        "failed": [{"condition_id": i, "error": e} for i, e in failed],
    }


def stable_fraction_interval(counts: dict[str, int], stopping_class: str | None,
                             counted_unstable: int | None = None) -> list[float | None]:
    """The exact 95% interval of the stable fraction of the decided rows: Clopper–Pearson's
    for a fixed-size sample; for a sequential one stopped by ``stopping_class``'s quota,
    the inverse-sampling interval of that class's share (1 − it for ``unstable``).

    When the quota counted only ``counted_unstable`` of the unstable rows (some causes left
    out of the balanced table) and the unstable quota stopped the run, the stop fixed that
    count, not the stable fraction's complement: Clopper–Pearson's interval is then given,
    an approximation for a sequential sample."""
    decided = counts["stable"] + counts["unstable"]
    partial_unstable = counted_unstable is not None and counted_unstable != counts["unstable"]
    if stopping_class is None or (stopping_class == "unstable" and partial_unstable):
        return clopper_pearson(counts["stable"], decided)
    low, high = inverse_sampling_interval(counts[stopping_class], decided)
    return [low, high] if stopping_class == "stable" else [1 - high, 1 - low]


def timing_report(timing_path: Path) -> dict[str, Any]:
    """Solver wall-time quantiles [s] of the rows that were solved (failed rows excluded)."""
    timing = pq.read_table(timing_path)
    times = timing["wall_time_s"].drop_null().to_numpy()
    if not len(times):
        return {"n": 0}
    quantiles = np.quantile(times, [0.0, 0.1, 0.5, 0.9, 1.0])
    return {"n": int(len(times)), "mean_s": float(times.mean()), "total_s": float(times.sum()),
            **{f"q{int(q * 100):02d}_s": float(v)
               for q, v in zip((0.0, 0.1, 0.5, 0.9, 1.0), quantiles, strict=True)}}


def solver_time_figure(timing_path: Path) -> Figure:
    """Histogram of the solver wall time per condition, stable and unstable stacked."""
    timing = pq.read_table(timing_path).to_pydict()
    figure = Figure(figsize=(6, 3.5))
    axes = figure.subplots()
    series = {status: [t for t, s in zip(timing["wall_time_s"], timing["status"], strict=True)
                       if s == status and t is not None] for status in ("stable", "unstable")}
    axes.hist(list(series.values()), bins=30, stacked=True, label=list(series))
    axes.set_xlabel("PSV solve wall time per condition [s]")
    axes.set_ylabel("conditions")
    axes.legend()
    axes.set_title(f"{sum(map(len, series.values()))} solved conditions")
    return figure
