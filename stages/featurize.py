"""Stage featurize@<family>: one feature table per family of params.yaml's ``features:`` section.

    python stages/featurize.py --family statistical

reads data/steps.parquet and writes data/features/<family>.parquet (condition_id, label, one
column per <series>__<feature>, sorted by condition_id) and data/features/<family>.issues.json
(the steps where a feature could not be computed). MLflow: run ``featurize@<family>`` with the
family's features and their parameters, the counts of steps, columns and undefined values,
and the issues file as an artifact.
"""

from __future__ import annotations

from collections.abc import Sequence

import mlflow

from step_viability.config import load_stage_params
from step_viability.features.extract import plan_family
from step_viability.features.params import FeatureConfigError
from step_viability.features.table import (
    describe,
    feature_table,
    read_step_table,
    write_feature_table,
)
from step_viability.tracking.runs import log_metrics, stage_run
from step_viability.workspace import stage_parser


def main(argv: Sequence[str] | None = None) -> None:
    parser = stage_parser(__doc__, n_jobs_help=None, family_help="a key of features.families")
    args = parser.parse_args(argv)
    params = load_stage_params(args.params)
    layout = params.layout(args.root)
    try:
        plan = plan_family(params.features, args.family)
    except FeatureConfigError as error:
        parser.error(f"--family: {error}")

    features = {entry["label"]: {"name": entry["name"], **entry["params"]}
                for entry in describe(plan)}
    tracked = {"family": args.family, "series": list(plan.series), "features": features}
    stage = f"featurize@{args.family}"
    with stage_run(stage, params=tracked, record_path=layout.run_record(stage)):
        table, issues = feature_table(read_step_table(layout.steps, plan.series), plan,
                                      args.family)
        issues_path = layout.feature_issues(args.family)
        write_feature_table(table, issues, layout.features(args.family), issues_path)
        undefined = issues["not_computed"]
        log_metrics({"n_steps": issues["n_steps"], "n_columns": len(plan.columns),
                     "n_undefined_values": sum(map(len, undefined.values())),
                     "n_columns_with_undefined": len(undefined)})
        mlflow.log_artifact(str(issues_path))


if __name__ == "__main__":
    main()
