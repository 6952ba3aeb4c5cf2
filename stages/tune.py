"""Stage tune@<family>: Optuna over the forest's hyper-parameters inside nested CV.

    python stages/tune.py --family statistical

``tune`` (docs/modeling.md) with ``tuning.n_trials`` trials per study (the profile's
``tuning_trials`` when set) and the family's own TPE seed; the outer folds are
train@<family>'s, so the nested score compares fold for fold with the untuned forest. Writes
reports/tuning/<family>.json: the settings, ``skipped`` and ``result``: the nested 8 metrics
(pooled and per fold), ``gain_over_default`` (tuned − default forest on the outer folds, with
a paired bootstrap interval and a verdict, per metric), the per-outer-fold best inner and
held-out scores, ``best_params`` of the all-rows study, the ``seed`` and every trial
(``study`` = ``outer_<f>`` or ``all rows``; ``pruned``). ``n_trials: 0`` skips: the file then
says so. A progress bar on stderr counts the trials. MLflow: run ``tune@<family>`` with the
8 nested metrics, ``gain.<metric>`` (and ``_ci95_low``/``_ci95_high``), ``model.*`` = the
tuned forest's parameters (``model`` with the all-rows study's best), every completed
trial's inner score as ``inner_score.<study>`` at step = trial (logged as the trial ends) and
the result file as an artifact.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import mlflow
import optuna
import pandas as pd

from step_viability.command_line import checked_family, stage_parser, stage_progress
from step_viability.config import load_stage_params
from step_viability.modeling.design import load_design
from step_viability.modeling.groups import design_groups
from step_viability.modeling.metrics import evaluation_record
from step_viability.modeling.tuning import VERDICTS, TrialCallback, tune, tuned_forest_params
from step_viability.tracking.log import log_metrics, log_params
from step_viability.tracking.runs import stage_run
from step_viability.workspace import write_json

ALL_ROWS_STUDY = "all rows"


def _short(value: Any) -> str:
    """A parameter value for the summary line: floats to 3 significant digits."""
    return f"{value:.3g}" if isinstance(value, float) else str(value)


def study_name(outer_fold: int | None) -> str:
    """``outer_<f>`` for the study of outer fold f, ``all rows`` for the final study."""
    return ALL_ROWS_STUDY if outer_fold is None else f"outer_{outer_fold}"


def trial_logger(bar: Any = None) -> TrialCallback:
    """An ``on_trial`` hook logging each completed trial's inner score as a step of the
    active run's ``inner_score.<study>`` (``all_rows`` for the final study), and advancing
    ``bar`` (when given) by one trial, with the study and its best score so far."""
    best: dict[str, float] = {}

    def log_trial(trial: dict[str, Any]) -> None:
        study = study_name(trial["outer_fold"]).replace(" ", "_")
        if not trial["pruned"]:
            log_metrics({"inner_score": {study: trial["value"]}}, step=trial["trial"])
            best[study] = max(best.get(study, trial["value"]), trial["value"])
        if bar is not None:
            shown = f"{best[study]:.4f}" if study in best else "-"
            bar.set_postfix_str(f"{study}, best {trial['scoring']} {shown}", refresh=False)
            bar.update(1)
    return log_trial


def gain_metrics(gain: dict[str, dict[str, Any]]) -> dict[str, float]:
    """``gain_over_default`` as flat MLflow metrics: ``<metric>``, ``<metric>_ci95_low`` and
    ``<metric>_ci95_high`` (logged under ``gain.``)."""
    flat: dict[str, float] = {}
    for name, figures in gain.items():
        low, high = figures["gain_ci95"]
        flat |= {name: figures["gain"], f"{name}_ci95_low": low, f"{name}_ci95_high": high}
    return flat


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
    header = {"family": family, "n_trials": settings.n_trials,
              "n_startup_trials": settings.n_startup_trials, "search_trees": settings.search_trees,
              "pruning": settings.pruning, "scoring": settings.scoring,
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
        total = (modeling.cv.n_splits + 1) * settings.n_trials
        with stage_progress(stage, total, "trial") as bar:
            result = tune(design.X, design.y, modeling, args.n_jobs,
                          on_trial=trial_logger(bar), groups=groups, family=family)
        log_params({"model": tuned_forest_params(modeling, result.best_params)})
        mlflow.log_params({"tuning.family_seed": result.seed})
        log_metrics({**result.evaluation.metrics, "best_inner_score": result.best_inner_score,
                     "gain": gain_metrics(result.gain)})
        trials = result.trials.assign(study=result.trials["outer_fold"].map(
            lambda fold: study_name(None if pd.isna(fold) else int(fold))))
        write_json({**header, "skipped": False, "result": {
            "nested": evaluation_record(result.evaluation),
            "gain_over_default": result.gain,
            "seed": result.seed,
            "outer_folds": _records(result.outer_folds),
            "best_params": result.best_params,
            "best_inner_score": result.best_inner_score,
            "trials": _records(trials.drop(columns="outer_fold")),
        }}, layout.tuning(family))
        mlflow.log_artifact(str(layout.tuning(family)))
    gain = result.gain.get(settings.scoring, result.gain["roc_auc"])
    metric = settings.scoring if settings.scoring in result.gain else "roc_auc"
    low, high = gain["gain_ci95"]
    print(f"{stage}: nested {settings.scoring} "
          f"{result.evaluation.metrics[settings.scoring]:.4f}; {metric} tuned - default "
          f"{gain['gain']:+.4f} [{low:+.4f}, {high:+.4f}] ({VERDICTS[gain['verdict']]}); "
          f"{int(result.trials['pruned'].sum())} of {len(result.trials)} trials pruned; best "
          + ", ".join(f"{k} {_short(v)}" for k, v in sorted(result.best_params.items())))


if __name__ == "__main__":
    main()
