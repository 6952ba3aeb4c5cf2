"""Labelling throughput of the Dask executor: conditions per second at each worker count,
and the parallel efficiency between the smallest and the largest count.

    python benchmarks/label_throughput.py --workers 1 2 --n 40 --json PATH

Each worker count gets its own LocalCluster (single-threaded processes). A warm-up map of
one item per worker builds the per-process caches (a compiled solver, say) first; then the
timed map runs ``--n`` items end to end through ``map_to_parquet``: scheduling, result
shards and consolidation included, cluster start-up excluded. ``--repeats`` keeps the best
of several timed maps, which damps the noise of a shared machine.

``--dask-malloc-trim`` measures every worker count twice, side by side: as the executor
starts its workers (glibc's own malloc trimming) and with ``MALLOC_TRIM_THRESHOLD_=65536``,
the value Dask's nanny would give them, set in the driver's environment, which the spawned
workers inherit (docs/compute.md). The JSON then also holds the figures of the second arm
and the ratio of the two throughputs.

``--task module:function`` names the task; its module must also define ``RESULT_SCHEMA``
and ``failure_row`` (the task-module convention of ``docs/compute.md``). The default is the
real PSV labelling task, given the ``psv:`` settings of ``--params`` when it takes a
``settings_json`` argument. Items are ``--n`` conditions drawn (seeded by ``--seed``) from
the pool ``--items`` (``data/conditions.parquet``, the conditions stage's output); when that
file is missing the pool is built in memory from the ``dataset:`` section of ``--params``.
With ``psv.warm_start_library`` set, the task also gets the
library file ``--library``, as the label stage gives it.
"""

from __future__ import annotations

import argparse
import functools
import importlib
import inspect
import json
import os
import platform
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any
from unittest import mock

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from step_viability.compute.executor import map_to_parquet, start_local_cluster
from step_viability.compute.params import ComputeParams
from step_viability.config import load_params
from step_viability.dataset.labelling import library_reference
from step_viability.dataset.pool import build_pool
from step_viability.robot.model import build_model

DEFAULT_TASK = "step_viability.dataset.labelling:label_condition"


def load_task(dotted: str, settings_json: str,
              library: tuple[str, str] | None = None) -> tuple[Callable[[Any], dict], pa.Schema,
                                                               Callable[[Any, str], dict]]:
    """The task function named ``module:function`` (given ``settings_json`` and ``library``
    when it takes those arguments), and its module's ``RESULT_SCHEMA`` and ``failure_row``."""
    module_name, _, function_name = dotted.partition(":")
    if not function_name:
        raise SystemExit(f"--task must look like module:function, got {dotted!r}")
    module = importlib.import_module(module_name)
    missing = [name for name in (function_name, "RESULT_SCHEMA", "failure_row")
               if not hasattr(module, name)]
    if missing:
        raise SystemExit(f"module {module_name} lacks {missing}")
    task = getattr(module, function_name)
    parameters = inspect.signature(task).parameters
    if "settings_json" in parameters:
        task = functools.partial(task, settings_json=settings_json)
    if library is not None and "library" in parameters:
        task = functools.partial(task, library=library)
    return task, module.RESULT_SCHEMA, module.failure_row


def load_items(items_path: Path, params_path: Path, n: int, seed: int) -> list[dict[str, Any]]:
    """``n`` pool rows drawn without replacement (seeded), as dicts sorted by condition id.
    The pool is ``items_path``, or built from ``params_path`` when that file is missing."""
    if items_path.is_file():
        pool = pq.read_table(items_path)
    else:
        params = load_params(params_path)
        pool, _ = build_pool(params.dataset.grid, params.dataset.filters, params.psv,
                             build_model())
    if len(pool) < n:
        raise SystemExit(f"the pool has only {len(pool)} rows, --n asks for {n}")
    rows = np.sort(np.random.default_rng(seed).choice(len(pool), size=n, replace=False))
    return pool.take(rows).to_pylist()


DASK_MALLOC_TRIM = {"MALLOC_TRIM_THRESHOLD_": "65536"}  # distributed.yaml's pre-spawn value


def by_count(results: dict[int, dict[str, Any]], key: str) -> dict[str, Any]:
    """``key`` of each worker count's result, keyed by the count as a string (JSON)."""
    return {str(w): result[key] for w, result in results.items()}


def measure(task: Callable[[Any], dict], schema: pa.Schema,
            failure_row: Callable[[Any, str], dict], items: list[dict[str, Any]],
            n_workers: int, repeats: int,
            worker_variables: dict[str, str] | None = None) -> dict[str, Any]:
    """Best wall time of ``repeats`` timed maps of ``items`` on ``n_workers`` workers,
    spawned with ``worker_variables`` in their environment."""
    with (mock.patch.dict(os.environ, worker_variables or {}),
          start_local_cluster(n_workers) as cluster,
          tempfile.TemporaryDirectory() as scratch):
        settings = ComputeParams(scheduler_address=cluster.scheduler_address, retries=0)

        def timed_map(run_items: list[dict[str, Any]], name: str) -> Any:
            return map_to_parquet(task, run_items, schema=schema, failure_row=failure_row,
                                  shard_dir=Path(scratch) / name / "shards",
                                  output_path=Path(scratch) / name / "out.parquet",
                                  fingerprint=name, settings=settings, progress=False)

        timed_map(items[:n_workers], "warm-up")
        runs = [timed_map(items, f"run-{repeat}") for repeat in range(repeats)]
    best = min(runs, key=lambda summary: summary.wall_time_s)
    return {"wall_time_s": best.wall_time_s,
            "conditions_per_s": len(items) / best.wall_time_s,
            "status_counts": best.status_counts}


def main(argv: list[str] | None = None) -> dict[str, Any]:
    """Parse arguments, measure every worker count, print a table, write ``--json``."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--n", type=int, default=40, help="conditions per timed map")
    parser.add_argument("--task", default=DEFAULT_TASK, help="module:function")
    parser.add_argument("--items", type=Path, default=Path("data/conditions.parquet"),
                        help="parquet of pool conditions")
    parser.add_argument("--params", type=Path, default=Path("params.yaml"))
    parser.add_argument("--seed", type=int, default=0, help="seed of the condition draw")
    parser.add_argument("--repeats", type=int, default=1, help="timed maps per worker count")
    parser.add_argument("--dask-malloc-trim", action="store_true",
                        help="also measure with Dask's MALLOC_TRIM_THRESHOLD_=65536")
    parser.add_argument("--library", type=Path, default=None,
                        help="the warm-start library, when psv.warm_start_library "
                             "is set (default: the library stage's "
                             "output)")
    parser.add_argument("--json", type=Path, default=None, help="write the results here")
    args = parser.parse_args(argv)
    if min(args.workers) < 1 or args.n < max(args.workers) or args.repeats < 1:
        parser.error("need --workers >= 1, --n >= the largest worker count, --repeats >= 1")

    params = load_params(args.params)
    psv = params.psv
    # the label stage's search: from its library, when it uses one
    library = library_reference(psv, args.library or params.layout(Path(".")).plan_library)
    task, schema, failure_row = load_task(args.task, psv.model_dump_json(), library)
    items = load_items(args.items, args.params, args.n, args.seed)
    load_before = os.getloadavg()[0]
    by_workers, with_dask_trim = {}, {}
    for w in sorted(set(args.workers)):  # the two arms side by side at each count
        by_workers[w] = measure(task, schema, failure_row, items, w, args.repeats)
        if args.dask_malloc_trim:
            with_dask_trim[w] = measure(task, schema, failure_row, items, w, args.repeats,
                                        DASK_MALLOC_TRIM)
    throughput = {w: result["conditions_per_s"] for w, result in by_workers.items()}
    base = min(throughput)
    efficiency = {w: throughput[w] / (w / base * throughput[base]) for w in throughput}
    results = {
        "task": args.task,
        "n_conditions": args.n,
        "repeats": args.repeats,
        "workers": sorted(throughput),
        "conditions_per_s": {str(w): value for w, value in throughput.items()},
        "wall_time_s": by_count(by_workers, "wall_time_s"),
        "status_counts": by_count(by_workers, "status_counts"),
        "parallel_efficiency": efficiency[max(throughput)] if len(throughput) > 1 else None,
        "parallel_efficiency_by_workers": {str(w): value for w, value in efficiency.items()},
        **({"dask_malloc_trim": {
            **{key: by_count(with_dask_trim, key)
               for key in ("conditions_per_s", "wall_time_s", "status_counts")},
            "throughput_ratio_without_to_with": {
                str(w): throughput[w] / r["conditions_per_s"] for w, r in with_dask_trim.items()},
        }} if with_dask_trim else {}),
        "cpu_count": os.cpu_count(),
        "load_average_1min": {"before": load_before, "after": os.getloadavg()[0]},
        "python": platform.python_version(),
    }

    print(f"{args.task}, {args.n} conditions, best of {args.repeats}")
    print(f"{'workers':>7}  {'cond/s':>8}  {'wall s':>7}  {'efficiency':>10}")
    for w in sorted(throughput):
        print(f"{w:>7}  {throughput[w]:>8.2f}  {by_workers[w]['wall_time_s']:>7.2f}  "
              f"{efficiency[w]:>10.3f}")
    for w, r in with_dask_trim.items():
        print(f"{w:>7}  {r['conditions_per_s']:>8.2f}  {r['wall_time_s']:>7.2f}  "
              f"(MALLOC_TRIM_THRESHOLD_=65536: "
              f"{throughput[w] / r['conditions_per_s']:.2f}x slower)")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(results, indent=2) + "\n")
    return results


if __name__ == "__main__":
    main(sys.argv[1:])
