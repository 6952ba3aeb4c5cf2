"""Stage ablate: per family, forests on the top-k features of each importance method and the
PCA-k reference (paper Table 3), on the folds of train@<family>.

    python stages/ablate.py

Writes reports/metrics/ablation.json (DVC metrics: ``families.<family>.<arm>`` → the 8
metrics, plus ``k`` and ``selection``), reports/ablation/details.json (per arm and fold the
selected features and metrics, PCA's kept variance), reports/ablation/oof.csv (family, arm,
row_id, fold, y_true, p_stable) and reports/ablation/roc.csv (family, arm, fpr, tpr,
threshold; Figure 6). MLflow: one child per (family, arm) with the same 8 metric names.
"""

from __future__ import annotations

from collections.abc import Sequence

import mlflow
import pandas as pd

from step_viability.config import load_stage_params
from step_viability.modeling import ablate
from step_viability.report.results import (
    Layout,
    evaluation_record,
    load_design,
    stage_parser,
    write_csv,
    write_json,
)
from step_viability.tracking import child_run, log_metrics, stage_run


def main(argv: Sequence[str] | None = None) -> None:
    parser = stage_parser(__doc__, n_jobs_help="worker processes / threads")
    args = parser.parse_args(argv)
    params = load_stage_params(args.params)
    layout, modeling = Layout(args.root), params.modeling
    settings = modeling.ablation

    tracked = {"model": modeling.model, "cv": modeling.cv, "metrics": modeling.metrics,
               "importance": modeling.importance, "ablation": settings}
    metrics, details, oof, roc = {}, {}, [], []
    with stage_run("ablate", params=tracked, record_path=layout.run_record("ablate")):
        for family in params.features.families:
            design = load_design(layout, family)
            result = ablate(design.X, design.y, modeling, args.n_jobs)
            metrics[family] = {arm: value.evaluation.metrics
                               for arm, value in result.arms.items()}
            details[family] = {
                "pca_explained_variance": list(result.pca_explained_variance),
                "arms": {arm: {**evaluation_record(value.evaluation),
                               "features": [list(f) for f in value.features]}
                         for arm, value in result.arms.items()},
                "data": design.summary(),
            }
            for arm, value in result.arms.items():
                oof.append(value.cv.oof.assign(family=family, arm=arm))
                roc.append(value.evaluation.roc.assign(family=family, arm=arm))
                with child_run(f"{family}/{arm}", params={"family": family, "arm": arm,
                                                          "k": settings.k,
                                                          "selection": settings.selection}):
                    log_metrics(metrics[family][arm])

        write_json({"k": settings.k, "selection": settings.selection, "families": metrics},
                   layout.ablation_metrics)
        write_json(details, layout.ablation_details)
        lead = ["family", "arm"]
        for frames, path in ((oof, layout.ablation_oof), (roc, layout.ablation_roc)):
            table = pd.concat(frames, ignore_index=True)
            write_csv(table[lead + [c for c in table.columns if c not in lead]], path)
        for path in (layout.ablation_metrics, layout.ablation_details):
            mlflow.log_artifact(str(path))
    print(pd.DataFrame({(f, a): m for f, arms in metrics.items() for a, m in arms.items()})
          .T[["roc_auc", "balanced_accuracy"]].to_string())


if __name__ == "__main__":
    main()
