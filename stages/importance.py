"""Stage importance@<family>: MDI, Extra Trees MDI, held-out permutation and SHAP of one
feature family.

    python stages/importance.py --family statistical

The forest is cross-validated exactly as in train@<family> (same folds, same seeds, hence the
same fold forests) and its features are ranked by the four methods (docs/modeling.md).
Writes reports/importance/<family>/importance.json (tidy lists with a ``family`` column:
``features`` (every feature and method: raw score, percent, rank), ``by_series`` (paper
Figure 4), ``top`` (the ``importance.top_k`` best, Figure 5); the CV metrics of the explained
forests) and reports/importance/<family>/shap.csv (row_id, feature, shap, value of the
explained steps). The report draws the figures of every family. MLflow: run
``importance@<family>`` with the 8 metrics and ``percent.<method>.<series>``, the per-series
and top-k figures as artifacts.
"""

from __future__ import annotations

from collections.abc import Sequence

import mlflow

from step_viability.config import load_stage_params
from step_viability.modeling.cross_validation import assign_folds, cross_validate
from step_viability.modeling.design import load_design
from step_viability.modeling.estimators import make_forest
from step_viability.modeling.groups import design_groups
from step_viability.modeling.importance import by_series, compute_importances, shap_table, top_k
from step_viability.modeling.metrics import evaluate
from step_viability.report.figures import series_importance_figure, top_features_figure
from step_viability.tracking.runs import log_figure_artifact, log_metrics, stage_run
from step_viability.workspace import checked_family, stage_parser, write_csv, write_json


def main(argv: Sequence[str] | None = None) -> None:
    parser = stage_parser(__doc__, family_help="a key of features.families")
    args = parser.parse_args(argv)
    params = load_stage_params(args.params)
    family = checked_family(parser, args.family, list(params.features.families))
    layout, modeling = params.layout(args.root), params.modeling

    design = load_design(layout, family)
    stage = f"importance@{family}"
    tracked = {"family": family, "model": modeling.model, "cv": modeling.cv,
               "metrics": modeling.metrics, "importance": modeling.importance}
    with stage_run(stage, params=tracked, record_path=layout.run_record(stage)):
        grid = params.dataset.grid
        groups = design_groups(layout, design.X.index.to_numpy(), modeling.cv,
                               grid.angle_step, grid.speed_step)
        folds = assign_folds(design.y, modeling.cv, groups)
        cv_result = cross_validate(design.X, design.y, make_forest(modeling.model, args.n_jobs),
                                   folds)
        result = compute_importances(design.X, design.y, cv_result, modeling, args.n_jobs)
        cv_metrics = evaluate(cv_result.oof, modeling.metrics.threshold).metrics
        per_series = by_series(result.table).assign(family=family)
        top = top_k(result.table, modeling.importance.top_k).assign(family=family)
        write_csv(shap_table(result.shap_values, design.X), layout.shap(family))
        write_json({"family": family, "methods": list(result.table["method"].unique()),
                    "top_k": modeling.importance.top_k, "cv_metrics": cv_metrics,
                    "features": result.table.assign(family=family).to_dict(orient="records"),
                    "by_series": per_series.to_dict(orient="records"),
                    "top": top.to_dict(orient="records")},
                   layout.importance(family))

        mlflow.log_params({"n_rows": len(design.X), "n_features": design.X.shape[1]})
        log_metrics({**cv_metrics, "percent": {
            method: dict(zip(rows["series"], rows["percent"], strict=True))
            for method, rows in per_series.groupby("method", sort=False)}})
        mlflow.log_artifact(str(layout.importance(family)))
        log_figure_artifact(series_importance_figure(per_series), "by_series.png")
        log_figure_artifact(top_features_figure(top), "top_features.png")
    leaders = per_series.groupby("method", sort=False).first()
    print(f"{stage}:\n{leaders[['series', 'percent']].to_string()}")


if __name__ == "__main__":
    main()
