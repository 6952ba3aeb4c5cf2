"""Stage train@<family>: a random forest on one feature family, or on the initial state.

    python stages/train.py --family statistical     # data/features/statistical.parquet
    python stages/train.py --family initial         # the 10 S1_* values of data/steps.parquet

Stratified K-fold CV (``cv``) of ``make_forest(model)``; writes the out-of-fold
predictions reports/oof/<family>.csv, the 8 metrics pooled and per fold
reports/metrics/<family>.json (plus the data summary and the columns dropped for non-finite
values), the ROC points reports/plots/roc_<family>.csv and the forest refitted on every row,
models/<family>.skops. MLflow: run ``train@<family>`` with the 8 metrics, the folds' as
``fold.<metric>`` at step = fold, the files as artifacts and the forest as an MLflow model
(skops, with its signature and an input example).
"""

from __future__ import annotations

from collections.abc import Sequence

import mlflow
from mlflow.models import infer_signature

from step_viability.config import load_stage_params
from step_viability.features.params import INITIAL
from step_viability.modeling.cross_validation import assign_folds, cross_validate
from step_viability.modeling.design import load_design
from step_viability.modeling.estimators import make_forest
from step_viability.modeling.groups import design_groups
from step_viability.modeling.metrics import evaluate, evaluation_record
from step_viability.persistence import SKOPS_TRUSTED_TYPES, save_model
from step_viability.report.figures import roc_figure
from step_viability.tracking.runs import log_figure_artifact, log_metrics, stage_run
from step_viability.workspace import checked_family, stage_parser, write_csv, write_json


def main(argv: Sequence[str] | None = None) -> None:
    parser = stage_parser(__doc__, family_help="'initial' or a key of features.families")
    args = parser.parse_args(argv)
    params = load_stage_params(args.params)
    layout = params.layout(args.root)
    name = checked_family(parser, args.family, [*params.features.families, INITIAL])

    modeling = params.modeling
    design = load_design(layout, name)
    stage = f"train@{name}"
    tracked = {"family": name, "model": modeling.model, "cv": modeling.cv,
               "metrics": modeling.metrics}
    with stage_run(stage, params=tracked, record_path=layout.run_record(stage)):
        grid = params.dataset.grid
        groups = design_groups(layout, design.X.index.to_numpy(), modeling.cv,
                               grid.angle_step, grid.speed_step)
        folds = assign_folds(design.y, modeling.cv, groups)
        cv_result = cross_validate(design.X, design.y, make_forest(modeling.model, args.n_jobs),
                                   folds)
        evaluation = evaluate(cv_result.oof, modeling.metrics.threshold)
        model = make_forest(modeling.model, args.n_jobs).fit(design.X, design.y)

        write_csv(cv_result.oof, layout.oof(name))
        write_csv(evaluation.roc, layout.roc(name))
        record = {"name": name, **evaluation_record(evaluation), "data": design.summary()}
        write_json(record, layout.metrics(name))
        save_model(model, layout.model(name))

        mlflow.log_params({"n_rows": len(design.X), "n_features": design.X.shape[1]})
        log_metrics(evaluation.metrics)
        for fold, fold_metrics in record["folds"].items():
            log_metrics({"fold": fold_metrics}, step=int(fold.removeprefix("fold_")))
        for path in (layout.metrics(name), layout.oof(name)):
            mlflow.log_artifact(str(path))
        mlflow.sklearn.log_model(
            model, name="model", signature=infer_signature(design.X, model.predict(design.X)),
            input_example=design.X.head(2), serialization_format="skops",
            skops_trusted_types=list(SKOPS_TRUSTED_TYPES))
        log_figure_artifact(roc_figure({name: {name: evaluation.roc}}, "Out-of-fold ROC"),
                            f"roc_{name}.png")
    summary = ", ".join(f"{k} {v:.4f}" for k, v in evaluation.metrics.items())
    print(f"{stage}: {len(design.X)} rows, {design.X.shape[1]} features "
          f"({len(design.dropped)} dropped); {summary}")


if __name__ == "__main__":
    main()
