"""Stage library: the warm-start library of plans for the PSV search, on Dask.

    python stages/library.py

reads data/conditions.parquet; labels a uniform draw of psv.warm_start_library conditions
(the profile's n_library when it sets one) with the cold search (resumable shards in
data/psv_library/shards) and writes data/psv_library.parquet (every outcome, and the plans
of the certificates on the default mesh; psv/library.py) and reports/dataset/library.json.
With null it writes an empty library and the label stage's search uses none.
"""

from __future__ import annotations

from collections.abc import Sequence

import pyarrow.parquet as pq

from step_viability.config import load_stage_params
from step_viability.dataset.label_run import build_plan_library, library_report
from step_viability.dataset.params import library_size
from step_viability.dataset.selection import library_subset
from step_viability.tracking.runs import log_json_artifact, log_metrics, stage_run
from step_viability.workspace import stage_parser, write_json


def main(argv: Sequence[str] | None = None) -> None:
    parser = stage_parser(__doc__, n_jobs_help=None)
    parser.add_argument("--no-progress", action="store_true")
    args = parser.parse_args(argv)
    params = load_stage_params(args.params)
    layout = params.layout(args.root)
    psv = params.psv
    pool = pq.read_table(layout.conditions)
    n_library = library_size(psv.warm_start_library, params.active_profile)
    ids = library_subset(pool, n_library, params.dataset.seed)
    tracked = {"psv": params.psv, "n_library": n_library,
               "dataset": {"seed": params.dataset.seed},
               "compute": params.compute.model_dump(exclude={"scheduler_address"})}
    with stage_run("library", params=tracked, record_path=layout.run_record("library")):
        build_plan_library(pool, ids, params.psv, params.dataset.grid, params.compute,
                           layout.library_shards, layout.plan_library,
                           progress=not args.no_progress)
        report = library_report(layout.plan_library)
        write_json(report, layout.dataset_report("library"))
        log_json_artifact(report, "library.json")
        log_metrics({k: v for k, v in report.items() if isinstance(v, int)})
    counts = report["counts"]
    print(f"warm-start library: {report['n_drawn']} conditions drawn, "
          + ", ".join(f"{counts[name]} {name}" for name in counts)
          + f"; it keeps the {report['n_plans']} certificates on the default mesh")


if __name__ == "__main__":
    main()
