"""Stage tune@<family>: Optuna over the forest's hyper-parameters inside nested CV.

    python stages/tune.py --family statistical

``tune`` (docs/modeling.md) with ``tuning.n_trials`` trials per study; the outer folds are
train@<family>'s, so the nested score compares fold for fold with the untuned forest. Writes
reports/tuning/<family>.json: the settings, ``skipped`` and ``result``: the nested 8 metrics
(pooled and per fold), the per-outer-fold best inner and held-out scores, ``best_params`` of
the all-rows study and every trial (``study`` = ``outer_<f>`` or ``all rows``). ``n_trials:
0`` skips: the file then says so. MLflow: run ``tune@<family>`` with the 8 nested metrics,
``model.*`` = the tuned forest's parameters (``model`` with the all-rows study's best), every
trial's inner score as ``inner_score.<study>`` at step = trial (logged as the trial ends) and
the result file as an artifact.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import mlflow
import optuna
import pandas as pd

from step_viability.config import load_stage_params
from step_viability.modeling.design import load_design
from step_viability.modeling.groups import design_groups
from step_viability.modeling.metrics import evaluation_record
from step_viability.modeling.tuning import TrialCallback, tune, tuned_forest_params
from step_viability.tracking.runs import log_metrics, log_params, stage_run
from step_viability.workspace import checked_family, stage_parser, write_json

ALL_ROWS_STUDY = "all rows"


def study_name(outer_fold: int | None) -> str:
    """``outer_<f>`` for the study of outer fold f, ``all rows`` for the final study."""
    return ALL_ROWS_STUDY if outer_fold is None else f"outer_{outer_fold}"


def trial_logger() -> TrialCallback:
    """An ``on_trial`` hook logging each trial's inner score as a step of the active run's
    ``inner_score.<study>`` (``all_rows`` for the final study)."""
    def log_trial(trial: dict[str, Any]) -> None:
        study = study_name(trial["outer_fold"]).replace(" ", "_")
        log_metrics({"inner_score": {study: trial["value"]}}, step=trial["trial"])
    return log_trial


def _records(table: pd.DataFrame) -> list[dict[str, Any]]:
    """Rows as dicts with None where the table has NaN (``class_weight: None`` becomes NaN
    in a table; JSON has null for it, not the non-standard NaN)."""
    return table.astype(object).where(table.notna(), None).to_dict(orient="records")


def main(argv: Sequence[str] | None = None) -> None:
    parser = stage_parser(__doc__, family_help="a key of features.families")
    args = parser.parse_args(argv)
    params = load_stage_params(args.params)
    family = checked_family(parser, args.family, list(params.features.families))
    layout, modeling = params.layout(args.root), params.modeling
    settings = modeling.tuning
    optuna.logging.set_verbosity(optuna.logging.WARNING)

    stage = f"tune@{family}"
    header = {"family": family, "n_trials": settings.n_trials, "scoring": settings.scoring,
              "inner_splits": settings.inner_splits}
    tracked = {"family": family, "cv": modeling.cv, "metrics": modeling.metrics,
               "tuning": settings}
    with stage_run(stage, params=tracked, record_path=layout.run_record(stage)):
        if settings.n_trials == 0:
            write_json({**header, "skipped": True, "reason": "tuning.n_trials is 0"},
                       layout.tuning(family))
            log_params({"model": modeling.model})
            mlflow.set_tag("skipped", "true")
            print(f"{stage}: skipped (tuning.n_trials is 0)")
            return
        design = load_design(layout, family)
        mlflow.log_params({"n_rows": len(design.X), "n_features": design.X.shape[1]})
        grid = params.dataset.grid
        groups = design_groups(layout, design.X.index.to_numpy(), modeling.cv,
                               grid.angle_step, grid.speed_step)
        result = tune(design.X, design.y, modeling, args.n_jobs, on_trial=trial_logger(),
                      groups=groups)
        log_params({"model": tuned_forest_params(modeling, result.best_params)})
        log_metrics({**result.evaluation.metrics, "best_inner_score": result.best_inner_score})
        trials = result.trials.assign(study=result.trials["outer_fold"].map(
            lambda fold: study_name(None if pd.isna(fold) else int(fold))))
        write_json({**header, "skipped": False, "result": {
            "nested": evaluation_record(result.evaluation),
            "outer_folds": _records(result.outer_folds),
            "best_params": result.best_params,
            "best_inner_score": result.best_inner_score,
            "trials": _records(trials.drop(columns="outer_fold")),
        }}, layout.tuning(family))
        mlflow.log_artifact(str(layout.tuning(family)))
    print(f"{stage}: nested {settings.scoring} "
          f"{result.evaluation.metrics[settings.scoring]:.4f}, best {result.best_params}")


if __name__ == "__main__":
    main()
