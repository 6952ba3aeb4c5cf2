"""Stage conditions: the grid of section 2.3 and its three filters, as the pool of conditions.

    python stages/conditions.py

writes data/conditions.parquet (the pool: condition_id, S1_Q1..S1_dQ5, the CoM state and the
capture ratio of S1) and reports/dataset/conditions.json (counts after the grid and after each
filter, the pool size against the paper's 74,618).
"""

from __future__ import annotations

from collections.abc import Sequence

from step_viability.config import load_stage_params
from step_viability.dataset.pool import build_pool
from step_viability.robot.model import build_model
from step_viability.tracking.runs import log_metrics, stage_run
from step_viability.workspace import stage_parser, write_json, write_table


def main(argv: Sequence[str] | None = None) -> None:
    parser = stage_parser(__doc__, n_jobs_help=None)
    args = parser.parse_args(argv)
    params = load_stage_params(args.params)
    layout = params.layout(args.root)

    dataset = params.dataset
    limits = {name: getattr(params.psv, name)
              for name in ("step_duration", "max_step_length", "min_com_height")}
    with stage_run("conditions", params={"dataset": {"grid": dataset.grid,
                                                     "filters": dataset.filters},
                                         "psv": limits},
                   record_path=layout.run_record("conditions")):
        table, report = build_pool(dataset.grid, dataset.filters, params.psv, build_model())
        write_table(table, layout.conditions)
        write_json(report, layout.dataset_report("conditions"))
        log_metrics({key: report[key] for key in
                     ("n_grid_states", "n_after_filter", "n_passing_filter_alone", "pool_size",
                      "pool_over_paper", "n_postures")})
    print(f"pool: {report['pool_size']} conditions (paper: {report['paper_pool_size']}), "
          f"from {report['n_grid_states']} grid states")


if __name__ == "__main__":
    main()
