"""Stage cv_groups: the champion's family under random and grouped cross-validation, with
the share of test states that have a grid neighbour in their training folds.

    python stages/cv_groups.py

For every scheme of cv.groups (none, posture, block of cv.block_size lattice steps;
modeling/groups.py), the same cv.n_splits and cv.seed: the folds of the balanced steps, the
leak (test states with a grid neighbour, one lattice step in one coordinate, in their
training folds) and the out-of-fold metrics, with bootstrap 95% intervals, of three forests:
the champion family's full-feature forest, the champion's own features (its deployed top-k,
chosen on all rows: the same columns under every scheme) and the initial-state baseline.
Writes reports/holdout/cv_groups.json (DVC metrics). MLflow: run ``cv_groups`` with the
figures as ``cv_groups.<scheme>.*``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import pandas as pd

from step_viability.command_line import stage_parser
from step_viability.config import load_stage_params
from step_viability.features.params import INITIAL
from step_viability.modeling.design import load_design
from step_viability.modeling.groups import lattice_indices, scheme_comparison, table_states
from step_viability.serving.artifact import load_champion
from step_viability.tracking.log import log_metrics
from step_viability.tracking.runs import stage_run
from step_viability.workspace import write_json

CHAMPION = "champion"  # the champion's deployed features, the same under every scheme


def without_lists(record: Any) -> Any:
    """``record`` with every ``<name>_ci95: [low, high]`` as ``<name>_ci95_low`` and
    ``_high``, and other lists dropped (``fold_sizes``…): a DVC and MLflow metrics mapping."""
    if not isinstance(record, dict):
        return record
    out: dict[str, Any] = {}
    for key, value in record.items():
        if isinstance(value, list):
            if key.endswith("_ci95") and len(value) == 2:
                out[f"{key}_low"], out[f"{key}_high"] = value
        elif value is not None:
            out[key] = without_lists(value)
    return out


def main(argv: Sequence[str] | None = None) -> None:
    parser = stage_parser(__doc__)
    args = parser.parse_args(argv)
    params = load_stage_params(args.params)
    layout, modeling = params.layout(args.root), params.modeling
    grid = params.dataset.grid

    manifest, _ = load_champion(layout.champion_dir)
    family = load_design(layout, manifest.family)
    initial = load_design(layout, INITIAL)
    if not family.X.index.equals(initial.X.index):
        parser.exit(2, f"error: data/features/{manifest.family}.parquet and data/steps.parquet "
                       "hold other steps: rerun featurize\n")
    designs: dict[str, pd.DataFrame] = {manifest.family: family.X,
                                        CHAMPION: family.X[list(manifest.columns)],
                                        INITIAL: initial.X}
    indices = lattice_indices(table_states(layout.steps, family.X.index.to_numpy()),
                              grid.angle_step, grid.speed_step)
    tracked = {"family": manifest.family, "candidate": manifest.candidate, "cv": modeling.cv,
               "model": modeling.model, "metrics": modeling.metrics,
               "holdout": modeling.holdout}
    with stage_run("cv_groups", params=tracked, record_path=layout.run_record("cv_groups")):
        schemes = scheme_comparison(designs, family.y.to_numpy(), indices, modeling.cv,
                                    modeling.model, modeling.metrics.threshold,
                                    modeling.holdout.bootstrap, modeling.holdout.seed,
                                    args.n_jobs)
        record = {"family": manifest.family, "champion": manifest.candidate,
                  "champion_features": list(manifest.columns),
                  "block_size": modeling.cv.block_size, "n_splits": modeling.cv.n_splits,
                  "active": modeling.cv.groups, "schemes": schemes}
        write_json(record, layout.holdout_result("cv_groups"))
        log_metrics({"cv_groups": without_lists(schemes)})
    for scheme, result in schemes.items():
        aucs = ", ".join(f"{name} {m['roc_auc']:.4f}" for name, m in result["models"].items())
        print(f"{scheme:8s} {result['n_groups']:5d} groups, neighbour in training "
              f"{result['leak']['share_with_neighbour_in_training']:.3f}: {aucs}")


if __name__ == "__main__":
    main()
