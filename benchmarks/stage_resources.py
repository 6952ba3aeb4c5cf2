"""Wall time and peak memory of every stage of one pipeline execution, from its MLflow runs.

    python benchmarks/stage_resources.py --json reports/paper/stages.json          # the latest
    python benchmarks/stage_resources.py --exp-name paper-run --json PATH          # dvc exp run -n
    python benchmarks/stage_resources.py --exp-name paper-run --pauses FILE --json PATH
    python benchmarks/stage_resources.py --exp-name paper-run --attempts 3 --json PATH   # 2 kills

Every stage run logs ``resources.wall_s``, ``resources.cpu_s``, ``resources.peak_rss_mb``
and ``resources.peak_child_rss_mb`` when it ends (``tracking.runs.process_resources``: the stage
process's own peak and the largest peak of a finished child, e.g. a Dask worker; concurrent
children are not summed). This script finds the pipeline's parent run (the latest one, or the
one of ``DVC_EXP_NAME`` = ``--exp-name``), takes the last run of each stage below it and
writes, per stage, those figures, ``cores_busy`` (CPU time over wall time) and the run's
start and end; then the pipeline's wall
time from its first stage's start to its last stage's end, the largest peak of any stage, and
the size of ``data/`` now. A stage DVC restored from its cache did not run and is absent.

A label stage that resumed from shards computed only part of its rows in this run: its record
says how many (``n_resumed``, ``n_computed``), and ``label_solver`` sums the solver wall time
of every labelled row (``data/labels/timing.parquet``), with that sum over the run's workers:
the labelling's wall time from empty at the load the rows were solved under.

A kill interrupts a pipeline: its parent run and the stage then running never finish, and
the rerun (``dvc exp run`` again) opens a new parent that resumes. ``--attempts N`` joins the
latest N parents (of ``--exp-name``) as the attempts of one execution; which parents those
are is the caller's knowledge, since a parent's status cannot tell (it reads FINISHED between
two stages). A stage that ran in several attempts keeps the last run's figures and lists the
earlier ones in ``earlier_attempts`` (a run killed before it ended is taken to end where the
next attempt's parent starts; its memory was never logged), and ``attempts_wall_s`` sums all
of them. The pipeline's wall time runs from the first attempt's first stage to the last
stage's end.

``--pauses FILE`` names the intervals in which the run's processes were stopped on purpose
(``kill -STOP`` on its process group, to measure something else on the machine, then
``kill -CONT``): lines ``<ISO 8601 time> STOP|CONT [comment]``. Each stage and the pipeline
then also get ``paused_s`` (the overlap of those intervals with their run) and
``running_wall_s`` (wall time without it).
"""

from __future__ import annotations

import argparse
import json
import os
from datetime import datetime
from pathlib import Path
from typing import Any

import pyarrow.compute as pc
import pyarrow.parquet as pq
from mlflow import MlflowClient
from mlflow.entities import Run

from step_viability.tracking.runs import EXPERIMENT_NAME_TAG, RUN_KIND_TAG, STAGE_TAG
from step_viability.tracking.store import EXPERIMENT_NAME, tracking_uri

ROOT = Path(__file__).resolve().parents[1]


def directory_bytes(path: Path) -> int:
    """Bytes of the regular files below ``path`` (symbolic links not followed)."""
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file() and not f.is_symlink())


def label_solver(timing_path: Path, n_workers: int) -> dict[str, Any] | None:
    """Rows, summed solver wall time [s] and that sum over ``n_workers`` of the labelled rows
    in ``timing_path``, or None when it is absent."""
    if not timing_path.is_file():
        return None
    times = pq.read_table(timing_path, columns=["wall_time_s"])["wall_time_s"]
    total = float(pc.sum(times).as_py() or 0.0)
    return {"n_rows": len(times), "solver_s": total, "n_workers": n_workers,
            "solver_s_per_worker": total / n_workers}


def read_pauses(path: Path) -> list[tuple[float, float]]:
    """The (stop, continue) intervals [ms since the epoch] of a pause log (module docstring);
    ``ValueError`` for a CONT without a STOP, or a STOP that never continued."""
    intervals, stopped = [], None
    for line in path.read_text().splitlines():
        if not line.strip():
            continue
        stamp, event, *_ = line.split()
        at = datetime.fromisoformat(stamp.replace("Z", "+00:00")).timestamp() * 1000
        if event == "STOP" and stopped is None:
            stopped = at
        elif event == "CONT" and stopped is not None:
            intervals.append((stopped, at))
            stopped = None
        else:
            raise ValueError(f"{path}: unexpected {event!r} in {line!r}")
    if stopped is not None:
        raise ValueError(f"{path}: the last STOP has no CONT")
    return intervals


def paused_seconds(start_ms: float, end_ms: float, pauses: list[tuple[float, float]]) -> float:
    """Seconds of [start_ms, end_ms] inside the pause intervals."""
    return sum(max(0.0, min(end_ms, b) - max(start_ms, a)) for a, b in pauses) / 1000


def attempt_parents(client: MlflowClient, experiment_id: str, exp_name: str | None = None,
                    n_attempts: int = 1) -> list[Run]:
    """The latest ``n_attempts`` pipeline parents (of ``exp_name``), oldest first."""
    wanted = f"tags.{RUN_KIND_TAG} = 'pipeline'" + (
        f" and tags.{EXPERIMENT_NAME_TAG} = '{exp_name}'" if exp_name else "")
    parents = client.search_runs([experiment_id], filter_string=wanted,
                                 order_by=["attributes.start_time DESC"],
                                 max_results=n_attempts)
    of = f" of experiment {exp_name!r}" if exp_name else ""
    if len(parents) < n_attempts:
        raise SystemExit(f"error: {n_attempts} attempts asked, {len(parents)} pipeline runs{of}")
    return parents[::-1]


def attempt_record(start_ms: int, end_ms: int, status: str,
                   pauses: list[tuple[float, float]] | None) -> dict[str, Any]:
    """An earlier run of a stage: its span, and without the pauses if given."""
    record = {"start_ms": start_ms, "end_ms": end_ms, "status": status,
              "wall_s": (end_ms - start_ms) / 1000}
    if pauses is not None:
        record["paused_s"] = paused_seconds(start_ms, end_ms, pauses)
        record["running_wall_s"] = record["wall_s"] - record["paused_s"]
    return record


def pipeline_resources(client: MlflowClient, exp_name: str | None = None,
                       pauses: list[tuple[float, float]] | None = None,
                       n_attempts: int = 1) -> dict[str, Any]:
    """The record of the module docstring for the latest ``n_attempts`` pipeline parents
    (of ``exp_name``), taken as the attempts of one execution."""
    experiment = client.get_experiment_by_name(EXPERIMENT_NAME)
    if experiment is None:
        raise SystemExit(f"error: no experiment {EXPERIMENT_NAME!r} in the store")
    parents = attempt_parents(client, experiment.experiment_id, exp_name, n_attempts)
    parent = parents[-1]
    next_attempt_start = {before.info.run_id: after.info.start_time
                          for before, after in zip(parents[:-1], parents[1:], strict=True)}
    runs = sorted((run for attempt in parents for run in client.search_runs(
        [experiment.experiment_id], max_results=5000,
        filter_string=f"tags.mlflow.parentRunId = '{attempt.info.run_id}' and "
                      f"tags.{RUN_KIND_TAG} = 'stage'")),
        key=lambda run: run.info.start_time)
    stages: dict[str, dict[str, Any]] = {}
    stage_ends: dict[str, int | None] = {}  # a stage's last run's end, or where a kill ended it
    label_workers = 1
    for run in runs:  # ascending start: the last run of a stage wins
        name = run.data.tags[STAGE_TAG]
        if name == "label":
            label_workers = int(run.data.params.get("compute.n_workers", 1))
        earlier = []
        if name in stages:
            before = stages[name]
            earlier = [*before.get("earlier_attempts", []), attempt_record(
                before["start_ms"], stage_ends[name] or run.info.start_time, before["status"],
                pauses)]
        stage_ends[name] = run.info.end_time or next_attempt_start.get(
            run.data.tags["mlflow.parentRunId"])
        metrics = run.data.metrics
        stages[name] = {
            **{key: metrics[key] for key in ("n_resumed", "n_computed") if key in metrics},
            "wall_s": metrics.get("resources.wall_s"),
            "cpu_s": metrics.get("resources.cpu_s"),
            "cores_busy": (metrics["resources.cpu_s"] / metrics["resources.wall_s"]
                           if metrics.get("resources.cpu_s") and metrics.get("resources.wall_s")
                           else None),
            "peak_rss_mb": metrics.get("resources.peak_rss_mb"),
            "peak_child_rss_mb": metrics.get("resources.peak_child_rss_mb"),
            "status": run.info.status,
            "start_ms": run.info.start_time, "end_ms": run.info.end_time,
        }
        if earlier:
            stages[name]["earlier_attempts"] = earlier
            stages[name]["attempts_wall_s"] = (
                sum(a["wall_s"] for a in earlier) + (stages[name]["wall_s"] or 0.0))
    starts = [s["start_ms"] for s in stages.values() if s["start_ms"]] + [
        a["start_ms"] for s in stages.values() for a in s.get("earlier_attempts", [])]
    ends = [s["end_ms"] for s in stages.values() if s["end_ms"]]
    peaks = [max(s["peak_rss_mb"] or 0.0, s["peak_child_rss_mb"] or 0.0) for s in stages.values()]
    paused = {}
    if pauses is not None:
        for stage in stages.values():
            if stage["start_ms"] and stage["end_ms"] and stage["wall_s"] is not None:
                stage["paused_s"] = paused_seconds(stage["start_ms"], stage["end_ms"], pauses)
                stage["running_wall_s"] = stage["wall_s"] - stage["paused_s"]
                if "earlier_attempts" in stage:
                    stage["attempts_running_wall_s"] = stage["running_wall_s"] + sum(
                        a["running_wall_s"] for a in stage["earlier_attempts"])
        if starts and ends:
            paused = {"pipeline_paused_s": paused_seconds(min(starts), max(ends), pauses)}
            paused["pipeline_running_wall_s"] = (
                (max(ends) - min(starts)) / 1000 - paused["pipeline_paused_s"])
    return {
        "pipeline_run": parent.info.run_name, "pipeline_run_id": parent.info.run_id,
        "attempt_run_ids": [attempt.info.run_id for attempt in parents],
        "params": dict(parent.data.params), "stages": stages,
        "pipeline_wall_s": (max(ends) - min(starts)) / 1000 if starts and ends else None,
        **paused,
        "max_peak_rss_mb": max(peaks, default=None),
        "data_bytes": directory_bytes(ROOT / "data") if (ROOT / "data").is_dir() else 0,
        "label_solver": label_solver(ROOT / "data" / "labels" / "timing.parquet",
                                     label_workers),
        "load_average": list(os.getloadavg()),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--exp-name", default=None, help="the DVC experiment's name")
    parser.add_argument("--attempts", type=int, default=1,
                        help="the latest N pipeline runs are the attempts of one execution")
    parser.add_argument("--pauses", type=Path, default=None,
                        help="log of the intervals the run was stopped (module docstring)")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    pauses = read_pauses(args.pauses) if args.pauses else None
    if args.attempts < 1:
        parser.error("--attempts must be at least 1")
    record = pipeline_resources(MlflowClient(tracking_uri(ROOT)), args.exp_name, pauses,
                                args.attempts)
    text = json.dumps(record, indent=2, sort_keys=True) + "\n"
    print(text, end="")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(text)


if __name__ == "__main__":
    main()
