"""Stage balance: equal numbers of stable and unstable labelled steps, spread over the
variable space, as the step table the featurize stage reads.

    python stages/balance.py

reads data/labels.parquet and data/conditions.parquet; writes data/steps.parquet and
reports/dataset/balance.json (counts, a warning when a class had fewer than n_per_class, the
unstable causes balanced (dataset.balance.unstable_causes) and those left out, the stable
fraction of the labelled sample against the paper's 44.4%, per-variable coverage, and the
steps outside the PSV's domain at t = 0, checked again on the steps: none when the pool
filter held).
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

import pyarrow.parquet as pq

from step_viability.command_line import stage_parser
from step_viability.config import load_stage_params
from step_viability.dataset.params import balanced_causes
from step_viability.dataset.selection import CoverageGrid
from step_viability.dataset.steps import balance_report, select_steps, write_steps
from step_viability.robot.model import build_model
from step_viability.tracking.log import log_json_artifact, log_metrics
from step_viability.tracking.runs import stage_run
from step_viability.workspace import write_json


def main(argv: Sequence[str] | None = None) -> None:
    parser = stage_parser(__doc__, n_jobs_help=None)
    args = parser.parse_args(argv)
    params = load_stage_params(args.params)
    layout = params.layout(args.root)

    dataset, profile = params.dataset, params.active_profile
    causes = balanced_causes(dataset.balance, profile)
    tracked = {"profile": params.profile, "n_per_class": profile.n_per_class,
               "unstable_causes": list(causes),
               "dataset": {"coverage_bins": dataset.coverage_bins, "seed": dataset.seed}}
    with stage_run("balance", params=tracked, record_path=layout.run_record("balance")):
        pool = pq.read_table(layout.conditions)
        coverage = CoverageGrid.of_pool(pool, dataset.coverage_bins)
        try:
            selection = select_steps(layout.labels, profile.n_per_class, coverage,
                                     dataset.seed, causes)
        except ValueError as error:
            print(f"error: {error}", file=sys.stderr)
            raise SystemExit(2) from None
        write_steps(layout.labels, selection, layout.steps)
        report = balance_report(selection, layout.labels, pool, build_model(), params.psv)
        write_json(report, layout.dataset_report("balance"))
        log_json_artifact(report, "balance.json")
        log_metrics({"n_per_class": report["n_per_class"], "n_steps": report["n_steps"],
                     "short_of_requested": report["short_of_requested"],
                     "labelled": {k: v for k, v in report["labelled"].items()}})
    if selection.short:
        print(f"warning: only {selection.n_per_class} steps per class (requested "
              f"{selection.n_per_class_requested}): the labelled sample has "
              f"{selection.available}; raise the profile's n_label", file=sys.stderr)
    print(f"steps: {report['n_steps']} ({report['n_per_class']} per class)")


if __name__ == "__main__":
    main()
