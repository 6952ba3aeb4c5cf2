"""Stage ablate@<family>: forests on the top-k features of each importance method and the
PCA-k reference (paper Table 3), on the folds of train@<family>.

    python stages/ablate.py --family statistical

Writes, in reports/ablation/<family>/: metrics.json (DVC metrics: ``arms.<arm>`` → the 8
metrics, plus ``family``, ``k`` and ``selection``), details.json (per arm and fold the selected
features and metrics, PCA's kept variance), oof.csv (family, arm, row_id, fold, y_true,
p_stable) and roc.csv (family, arm, fpr, tpr, threshold; Figure 6). MLflow: run
``ablate@<family>``, one child ``ablate@<family>/<arm>`` per arm with the same 8 metric names.
"""

from __future__ import annotations

from collections.abc import Sequence

import mlflow
import pandas as pd

from step_viability.config import load_stage_params
from step_viability.modeling.ablation import ablate
from step_viability.modeling.design import load_design
from step_viability.modeling.groups import design_groups
from step_viability.modeling.metrics import evaluation_record
from step_viability.tracking.runs import child_run, log_metrics, stage_run
from step_viability.workspace import checked_family, stage_parser, write_csv, write_json


def main(argv: Sequence[str] | None = None) -> None:
    parser = stage_parser(__doc__, n_jobs_help="worker processes / threads",
                          family_help="a key of features.families")
    args = parser.parse_args(argv)
    params = load_stage_params(args.params)
    family = checked_family(parser, args.family, list(params.features.families))
    layout, modeling = params.layout(args.root), params.modeling
    settings = modeling.ablation

    design = load_design(layout, family)
    stage = f"ablate@{family}"
    tracked = {"family": family, "model": modeling.model, "cv": modeling.cv,
               "metrics": modeling.metrics, "importance": modeling.importance,
               "ablation": settings}
    with stage_run(stage, params=tracked, record_path=layout.run_record(stage)):
        grid = params.dataset.grid
        groups = design_groups(layout, design.X.index.to_numpy(), modeling.cv,
                               grid.angle_step, grid.speed_step)
        result = ablate(design.X, design.y, modeling, args.n_jobs, groups)
        metrics = {arm: value.evaluation.metrics for arm, value in result.arms.items()}
        details = {
            "pca_explained_variance": list(result.pca_explained_variance),
            "arms": {arm: {**evaluation_record(value.evaluation),
                           "features": [list(f) for f in value.features]}
                     for arm, value in result.arms.items()},
            "data": design.summary(),
        }
        write_json({"family": family, "k": settings.k, "selection": settings.selection,
                    "arms": metrics}, layout.ablation_metrics(family))
        write_json(details, layout.ablation_details(family))
        lead = ["family", "arm"]
        oof = pd.concat([value.cv.oof.assign(family=family, arm=arm)
                         for arm, value in result.arms.items()], ignore_index=True)
        roc = pd.concat([value.evaluation.roc.assign(family=family, arm=arm)
                         for arm, value in result.arms.items()], ignore_index=True)
        for table, path in ((oof, layout.ablation_oof(family)), (roc, layout.ablation_roc(family))):
            write_csv(table[lead + [c for c in table.columns if c not in lead]], path)

        mlflow.log_params({"n_rows": len(design.X), "n_features": design.X.shape[1]})
        for arm in result.arms:
            with child_run(f"{stage}/{arm}", params={"family": family, "arm": arm,
                                                     "ablation.k": settings.k,
                                                     "ablation.selection": settings.selection}):
                log_metrics(metrics[arm])
        for path in (layout.ablation_metrics(family), layout.ablation_details(family)):
            mlflow.log_artifact(str(path))
    print(pd.DataFrame(metrics).T[["roc_auc", "balanced_accuracy"]].to_string())


if __name__ == "__main__":
    main()
