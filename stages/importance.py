"""Stage importance: MDI, Extra Trees MDI, held-out permutation and SHAP per feature family.

    python stages/importance.py

For every family of ``features.families`` the forest is cross-validated exactly as in
train@<family> (same folds, same seeds, hence the same fold forests) and its features are
ranked by the four methods (docs/modeling.md). Writes reports/importance/importance.json
(tidy lists with a ``family`` column: ``features`` (every feature and method: raw score,
percent, rank), ``by_series`` (paper Figure 4), ``top`` (the ``importance.top_k`` best,
Figure 5); and per family the CV metrics of the explained forests),
reports/importance/shap_<family>.csv (row_id, feature, shap, value of the explained steps) and
by_series.png, top_features.png, shap_summary.png. MLflow: one child per family with the
8 metrics, and below it one child per method with ``percent.<series>``.
"""

from __future__ import annotations

from collections.abc import Sequence

import mlflow
import pandas as pd

from step_viability.config import load_stage_params
from step_viability.modeling import (
    assign_folds,
    by_series,
    compute_importances,
    cross_validate,
    evaluate,
    make_forest,
    top_k,
)
from step_viability.report.figures import (
    save_png,
    series_importance_figure,
    shap_summary_figure,
    top_features_figure,
)
from step_viability.report.results import (
    Layout,
    load_design,
    shap_table,
    stage_parser,
    write_csv,
    write_json,
)
from step_viability.tracking import child_run, log_figure_artifact, log_metrics, stage_run


def main(argv: Sequence[str] | None = None) -> None:
    parser = stage_parser(__doc__)
    args = parser.parse_args(argv)
    params = load_stage_params(args.params)
    layout, modeling = Layout(args.root), params.modeling

    tracked = {"model": modeling.model, "cv": modeling.cv, "metrics": modeling.metrics,
               "importance": modeling.importance}
    tables: dict[str, list[pd.DataFrame]] = {"features": [], "by_series": [], "top": []}
    shap_tables, cv_metrics = [], {}
    with stage_run("importance", params=tracked, record_path=layout.run_record("importance")):
        for family in params.features.families:
            design = load_design(layout, family)
            folds = assign_folds(design.y, modeling.cv)
            forest = make_forest(modeling.model, args.n_jobs)
            cv_result = cross_validate(design.X, design.y, forest, folds)
            result = compute_importances(design.X, design.y, cv_result, modeling, args.n_jobs)
            cv_metrics[family] = evaluate(cv_result.oof, modeling.metrics.threshold).metrics
            per_series = by_series(result.table)
            tables["features"].append(result.table.assign(family=family))
            tables["by_series"].append(per_series.assign(family=family))
            tables["top"].append(top_k(result.table, modeling.importance.top_k)
                                 .assign(family=family))
            shap_long = shap_table(result.shap_values, design.X)
            write_csv(shap_long, layout.shap(family))
            shap_tables.append(shap_long.assign(family=family))

            with child_run(family, params={"family": family, **design.summary()}):
                log_metrics(cv_metrics[family])
                for method, rows in per_series.groupby("method", sort=False):
                    with child_run(f"{family}/{method}", params={"family": family,
                                                                 "method": method}):
                        log_metrics({"percent": dict(zip(rows["series"], rows["percent"],
                                                         strict=True))})

        combined = {key: pd.concat(frames, ignore_index=True) for key, frames in tables.items()}
        write_json({"methods": list(combined["features"]["method"].unique()),
                    "top_k": modeling.importance.top_k, "cv_metrics": cv_metrics,
                    **{key: table.to_dict(orient="records") for key, table in combined.items()}},
                   layout.importance)
        mlflow.log_artifact(str(layout.importance))
        figures = {
            "by_series.png": series_importance_figure(combined["by_series"]),
            "top_features.png": top_features_figure(combined["top"]),
            "shap_summary.png": shap_summary_figure(pd.concat(shap_tables, ignore_index=True)),
        }
        for file_name, figure in figures.items():
            save_png(figure, layout.importance_dir / file_name)
            log_figure_artifact(figure, file_name)
    leaders = combined["by_series"].groupby(["family", "method"], sort=False).first()
    print(leaders[["series", "percent"]].to_string())


if __name__ == "__main__":
    main()
