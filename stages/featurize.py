"""Stage featurize@<family>: one feature table per family of params.yaml's ``features:`` section.

    python stages/featurize.py --family statistical

reads data/steps.parquet and writes data/features/<family>.parquet (condition_id, label, one
column per <series>__<feature>, sorted by condition_id) and data/features/<family>.issues.json
(the steps where a feature could not be computed). MLflow: run ``featurize@<family>`` with the
family's features and their parameters, the counts of steps, columns and undefined values,
and the issues file as an artifact.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

import mlflow

from step_viability.config import load_stage_params
from step_viability.features.extract import plan_family
from step_viability.features.registry import FeatureConfigError
from step_viability.features.table import (
    describe,
    feature_table,
    read_step_table,
    write_feature_table,
)
from step_viability.tracking import log_metrics, stage_run


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--family", required=True, help="a key of features.families")
    parser.add_argument("--params", type=Path, default=Path("params.yaml"))
    parser.add_argument("--steps", type=Path, default=Path("data/steps.parquet"))
    parser.add_argument("--out-dir", type=Path, default=Path("data/features"))
    args = parser.parse_args(argv)
    params = load_stage_params(args.params)
    try:
        plan = plan_family(params.features, args.family)
    except FeatureConfigError as error:
        parser.error(f"--family: {error}")

    features = {entry["label"]: {"name": entry["name"], **entry["params"]}
                for entry in describe(plan)}
    tracked = {"family": args.family, "series": list(plan.series), "features": features}
    with stage_run(f"featurize@{args.family}", params=tracked):
        table, issues = feature_table(read_step_table(args.steps, plan.series), plan,
                                      args.family)
        issues_path = args.out_dir / f"{args.family}.issues.json"
        write_feature_table(table, issues, args.out_dir / f"{args.family}.parquet", issues_path)
        undefined = issues["not_computed"]
        log_metrics({"n_steps": issues["n_steps"], "n_columns": len(plan.columns),
                     "n_undefined_values": sum(map(len, undefined.values())),
                     "n_columns_with_undefined": len(undefined)})
        mlflow.log_artifact(str(issues_path))


if __name__ == "__main__":
    main()
