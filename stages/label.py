"""Stage label: the PSV engine over a subset of the pool (or all of it), on Dask.

    python stages/label.py

reads data/conditions.parquet and data/psv_library.parquet (the warm-start library, when
psv.warm_start_library is set); labels the profile's subset (with
dataset.label_sampling.stop_at_n_per_class, in the order of the draw until n_per_class
stable rows and n_per_class unstable rows of the causes the balanced table holds,
dataset.balance.unstable_causes); writes the result shards to data/labels/shards (resumable: a
rerun after an interruption computes only what is missing), data/labels.parquet (one row per
labelled condition, sorted by condition_id, failed rows included; no wall times, so reruns give
identical bytes), data/labels/timing.parquet (wall times), reports/dataset/labels.json
(counts, stable fraction, each cause's share) and reports/dataset/solver_time.{json,png}.
Runs on a LocalCluster of compute.n_workers processes, or on compute.scheduler_address /
DASK_SCHEDULER_ADDRESS.
"""

from __future__ import annotations

from collections.abc import Sequence

import pyarrow.parquet as pq

from step_viability.config import load_stage_params
from step_viability.dataset.label_run import (
    label_pool,
    label_report,
    solver_time_figure,
    timing_report,
)
from step_viability.dataset.params import balanced_causes, sequential_stop
from step_viability.dataset.selection import CoverageGrid, label_subset
from step_viability.tracking.runs import (
    log_figure_artifact,
    log_json_artifact,
    log_metrics,
    stage_run,
)
from step_viability.workspace import stage_parser, write_figure, write_json


def main(argv: Sequence[str] | None = None) -> None:
    parser = stage_parser(__doc__, n_jobs_help=None)
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    params = load_stage_params(args.params)
    layout = params.layout(args.root)

    dataset, profile = params.dataset, params.active_profile
    sampling = dataset.label_sampling
    pool = pq.read_table(layout.conditions)
    coverage = CoverageGrid.of_pool(pool, dataset.coverage_bins)
    ids = label_subset(pool, profile.n_label, sampling.method, sampling.variable,
                       sampling.value_range, sampling.bins, coverage, dataset.seed)
    stop = sequential_stop(sampling, profile)
    causes = balanced_causes(dataset.balance, profile)
    tracked = {"profile": params.profile, "n_label": profile.n_label,
               "stop_at_n_per_class": stop, "unstable_causes": list(causes), "psv": params.psv,
               "dataset": {"label_sampling": sampling, "coverage_bins": dataset.coverage_bins,
                           "seed": dataset.seed},
               "compute": params.compute.model_dump(exclude={"scheduler_address"})}
    with stage_run("label", params=tracked, record_path=layout.run_record("label")):
        run = label_pool(pool, ids, params.psv, dataset.grid, params.compute,
                         layout.label_shards, layout.labels, layout.label_timing,
                         progress=not args.no_progress, stop_at_n_per_class=stop,
                         library_path=layout.plan_library, unstable_causes=causes)
        drawn = "whole pool" if profile.n_label is None else sampling.method
        report = label_report(layout.labels, pool, drawn, sampling.variable,
                              sampling.value_range, sampling.bins, run.stopping_class, causes)
        timing = timing_report(layout.label_timing)
        write_json(report, layout.dataset_report("labels"))
        write_json(timing, layout.dataset_report("solver_time"))
        figure = solver_time_figure(layout.label_timing)
        write_figure(figure, layout.solver_time_figure, dpi=150, bbox_inches="tight")
        log_figure_artifact(figure, "solver_time.png")
        log_json_artifact(report, "labels.json")
        log_json_artifact(timing, "solver_time.json")
        stable_fraction = report["stable_fraction"]
        log_metrics({"n_labelled": report["n_labelled"], "counts": report["counts"],
                     **({"stable_fraction": stable_fraction} if stable_fraction is not None
                        else {}),
                     "n_resumed": run.summary.n_resumed, "n_computed": run.summary.n_computed,
                     "wall_time_s": run.summary.wall_time_s,
                     "solver_time": {k: v for k, v in timing.items() if k != "n"}})
    print(f"labelled {report['n_labelled']} ({run.summary.n_resumed} resumed from shards, "
          f"{run.summary.n_computed} computed): {report['counts']}, stable fraction "
          f"{report['stable_fraction']} (paper {report['paper_stable_fraction']})")


if __name__ == "__main__":
    main()
