"""Stage featurize@<family>: one feature table per family of params.yaml's ``features:`` section.

    python stages/featurize.py --family statistical

reads data/steps.parquet and writes data/features/<family>.parquet (condition_id, label, one
column per <series>__<feature>, sorted by condition_id) and data/features/<family>.issues.json
(the steps where a feature could not be computed).
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

from step_viability.features.extract import plan_family
from step_viability.features.spec import load_features_config
from step_viability.features.table import feature_table, read_step_table, write_feature_table


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--family", required=True, help="a key of features.families")
    parser.add_argument("--params", type=Path, default=Path("params.yaml"))
    parser.add_argument("--steps", type=Path, default=Path("data/steps.parquet"))
    parser.add_argument("--out-dir", type=Path, default=Path("data/features"))
    args = parser.parse_args(argv)

    plan = plan_family(load_features_config(args.params), args.family)
    table, issues = feature_table(read_step_table(args.steps, plan.series), plan, args.family)
    write_feature_table(
        table,
        issues,
        args.out_dir / f"{args.family}.parquet",
        args.out_dir / f"{args.family}.issues.json",
    )


if __name__ == "__main__":
    main()
