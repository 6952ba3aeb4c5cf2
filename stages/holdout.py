"""Stage holdout: continuous initial states between the grid points, labelled by the PSV.

    python stages/holdout.py

draws the held-out sequence (dataset/holdout.py: uniform in the region the grid discretises,
inside its hull, through the pool's filters; seeded by dataset.seed) and labels it with the
label stage's executor until the profile's n_holdout states have a label (a failed state is
replaced by the next one). Writes data/holdout.parquet (one row per labelled state, keyed by
holdout_id, failed rows included; no wall times, so reruns give identical bytes),
data/holdout/shards (resumable), data/holdout/timing.parquet (wall times) and
reports/dataset/holdout.json (the draw, the labels and their causes, the distance to the
lattice, and how many held-out states the pool holds: 0). Runs on a LocalCluster of
compute.n_workers processes, or on compute.scheduler_address / DASK_SCHEDULER_ADDRESS.
"""

from __future__ import annotations

from collections.abc import Sequence

import pyarrow.parquet as pq

from step_viability.config import load_stage_params
from step_viability.dataset.holdout import (
    holdout_report,
    label_holdout,
    sample_holdout_states,
    sampler_fingerprint,
    table_states,
)
from step_viability.robot.model import build_model
from step_viability.tracking.runs import log_json_artifact, log_metrics, stage_run
from step_viability.workspace import stage_parser, write_json


def reserve_of(n: int) -> int:
    """States drawn beyond ``n`` to replace failed ones: a tenth, at least 5 (none for 0)."""
    return max(5, n // 10) if n else 0


def main(argv: Sequence[str] | None = None) -> None:
    parser = stage_parser(__doc__, n_jobs_help=None)
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    params = load_stage_params(args.params)
    layout = params.layout(args.root)

    dataset, psv, n = params.dataset, params.psv, params.active_profile.n_holdout
    tracked = {"profile": params.profile, "n_holdout": n, "psv": psv,
               "dataset": {"grid": dataset.grid, "filters": dataset.filters,
                           "seed": dataset.seed},
               "compute": params.compute.model_dump(exclude={"scheduler_address"})}
    with stage_run("holdout", params=tracked, record_path=layout.run_record("holdout")):
        model = build_model()
        draw = sample_holdout_states(n + reserve_of(n), dataset.grid, dataset.filters, psv,
                                     model, dataset.seed)
        run = label_holdout(draw.states, n, psv, dataset.grid, params.compute,
                            layout.holdout_dir, layout.holdout,
                            sampler_fingerprint(dataset.grid, dataset.filters, psv,
                                                dataset.seed),
                            progress=not args.no_progress, library_path=layout.plan_library)
        pool = table_states(pq.read_table(layout.conditions))
        report = {**holdout_report(draw, layout.holdout, dataset.grid, {"pool": pool}),
                  "n_resumed": run["n_resumed"], "n_computed": run["n_computed"]}
        if report["in_training_tables"]["pool"]:
            raise RuntimeError(f"{report['in_training_tables']['pool']} held-out states are "
                               "grid states of the pool")
        write_json(report, layout.dataset_report("holdout"))
        log_json_artifact(report, "holdout.json")
        log_metrics({"n_labelled": report["n_labelled"], "counts": report["counts"],
                     "n_drawn": report["n_drawn"], "n_resumed": run["n_resumed"],
                     "n_computed": run["n_computed"]})
    print(f"held-out: {report['n_labelled']} labelled ({run['n_resumed']} resumed, "
          f"{run['n_computed']} computed): {report['counts']}; {report['n_drawn']} points "
          f"drawn, acceptance {report['acceptance']:.4f}" if report["n_drawn"] else
          "held-out: none (the profile's n_holdout is 0)")


if __name__ == "__main__":
    main()
