"""Hyper-parameter tuning of the forest with Optuna inside nested cross-validation.

Layout (K = ``cv.n_splits`` outer folds, J = ``tuning.inner_splits`` inner folds):

    for each outer fold f (the same folds as the untuned forest):
        study f (TPE, seed = tuning.seed + f) on the rows outside f only:
            each trial = the mean ``tuning.scoring`` of J inner folds of those rows
            (one of the 8 metric names; a threshold metric at ``metrics.threshold``)
        refit the best trial's forest on all rows outside f → p_stable of fold f's rows
    nested score = the 8 metrics of these outer OOF predictions

The outer rows never reach the study that tunes the model predicting them, so the nested
score estimates what tuning-then-training delivers on new steps; the best inner score of a
study is optimistic (it is a maximum over trials) and is reported only for comparison. A last
study (seed = tuning.seed + K) on all rows picks ``best_params``, the forest to deploy.

Searched: ``n_estimators``, ``max_depth`` (uniform integers), ``min_samples_leaf`` (log-uniform
integer), ``max_features`` (uniform fraction), ``class_weight`` (categorical), within
``tuning.search_space``; ``criterion`` and ``random_state`` stay as in ``model``.

``on_trial``, when given, is called after every trial of every study with a plain dict —
``outer_fold`` (None for the all-rows study), ``trial`` (0-based number in its study),
``n_rows`` (rows the study tunes on), ``scoring``, ``value`` (mean inner score),
``inner_scores``, ``params``, ``duration_s`` — e.g. to log each trial as a nested MLflow run.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import optuna
import pandas as pd

from step_viability.modeling.cross_validation import (
    as_labels,
    assign_folds,
    check_feature_table,
    cross_validate,
    oof_table,
    stable_probability,
)
from step_viability.modeling.estimators import make_forest
from step_viability.modeling.metrics import Evaluation, classification_metrics, evaluate
from step_viability.modeling.params import CrossValidationParams, ForestParams, ModelingParams

TrialCallback = Callable[[dict[str, Any]], None]


@dataclass(frozen=True)
class TuningResult:
    """``oof``/``evaluation``: outer OOF predictions of the tuned procedure and their 8 metrics
    (the nested, reportable score). ``outer_folds``: per outer fold ``fold``, ``n_rows``,
    ``best_inner_score``, ``held_out_score`` (same metric, on the outer fold) and the best
    parameters. ``trials``: every trial of every study (``outer_fold`` is <NA> for the
    all-rows study). ``best_params``/``best_inner_score``: the all-rows study's choice."""

    oof: pd.DataFrame
    evaluation: Evaluation
    outer_folds: pd.DataFrame
    trials: pd.DataFrame
    best_params: dict[str, Any]
    best_inner_score: float


def _suggest(trial: optuna.Trial, params: ModelingParams) -> dict[str, Any]:
    space = params.tuning.search_space
    return {
        "n_estimators": trial.suggest_int("n_estimators", *space.n_estimators),
        "max_depth": trial.suggest_int("max_depth", *space.max_depth),
        "min_samples_leaf": trial.suggest_int(
            "min_samples_leaf", *space.min_samples_leaf, log=True
        ),
        "max_features": trial.suggest_float("max_features", *space.max_features),
        "class_weight": trial.suggest_categorical("class_weight", list(space.class_weight)),
    }


def tuned_forest_params(params: ModelingParams, tuned: dict[str, Any]) -> ForestParams:
    """``params.model`` with the ``tuned`` hyper-parameters in place of its own."""
    return ForestParams(**{**params.model.model_dump(), **tuned})


def _run_study(
    X: pd.DataFrame,
    labels: np.ndarray,
    params: ModelingParams,
    n_jobs: int,
    study_index: int,
    outer_fold: int | None,
    on_trial: TrialCallback | None,
    groups: np.ndarray | None = None,
) -> optuna.Study:
    tuning = params.tuning
    inner_cv = CrossValidationParams(n_splits=tuning.inner_splits, seed=tuning.seed,
                                     groups=params.cv.groups, block_size=params.cv.block_size)
    inner_folds = assign_folds(labels, inner_cv, groups)

    def objective(trial: optuna.Trial) -> float:
        forest = make_forest(tuned_forest_params(params, _suggest(trial, params)), n_jobs)
        inner = cross_validate(X, labels, forest, inner_folds)
        scores = evaluate(inner.oof, params.metrics.threshold).fold_metrics[tuning.scoring]
        trial.set_user_attr("inner_scores", scores.tolist())
        return float(scores.mean())

    def report(study: optuna.Study, trial: optuna.trial.FrozenTrial) -> None:
        on_trial(
            {
                "outer_fold": outer_fold,
                "trial": trial.number,
                "n_rows": len(X),
                "scoring": tuning.scoring,
                "value": trial.value,
                "inner_scores": trial.user_attrs["inner_scores"],
                "params": dict(trial.params),
                "duration_s": trial.duration.total_seconds(),
            }
        )

    study = optuna.create_study(
        direction="maximize", sampler=optuna.samplers.TPESampler(seed=tuning.seed + study_index)
    )
    study.optimize(objective, n_trials=tuning.n_trials, callbacks=[report] if on_trial else None)
    return study


def _trial_rows(study: optuna.Study, outer_fold: int | None) -> list[dict[str, Any]]:
    return [
        {"outer_fold": outer_fold, "trial": t.number, "value": t.value, **t.params}
        for t in study.trials
    ]


def tune(
    X: pd.DataFrame,
    y: pd.Series | np.ndarray,
    params: ModelingParams,
    n_jobs: int = 1,
    on_trial: TrialCallback | None = None,
    groups: np.ndarray | None = None,
) -> TuningResult | None:
    """Nested-CV tuning (module docstring); ``None`` when ``tuning.n_trials`` is 0.
    ``groups`` (one per row) when ``cv.groups`` is set: the outer and the inner folds then
    keep every group whole."""
    if params.tuning.n_trials == 0:
        return None
    labels = as_labels(y)
    check_feature_table(X, labels.size)
    scoring, threshold = params.tuning.scoring, params.metrics.threshold
    folds = assign_folds(labels, params.cv, groups)
    p_stable = np.empty(labels.size)
    outer_rows, trial_rows = [], []
    for fold in range(params.cv.n_splits):
        train, held_out = folds != fold, folds == fold
        study = _run_study(X[train], labels[train], params, n_jobs, fold, fold, on_trial,
                           None if groups is None else groups[train])
        forest = make_forest(tuned_forest_params(params, study.best_params), n_jobs)
        forest.fit(X[train], labels[train])
        p_stable[held_out] = stable_probability(forest, X[held_out])
        outer_rows.append(
            {
                "fold": fold,
                "n_rows": int(train.sum()),
                "best_inner_score": study.best_value,
                "held_out_score": classification_metrics(
                    labels[held_out], p_stable[held_out], threshold
                )[scoring],
                **study.best_params,
            }
        )
        trial_rows += _trial_rows(study, fold)

    final = _run_study(X, labels, params, n_jobs, params.cv.n_splits, None, on_trial, groups)
    trial_rows += _trial_rows(final, None)
    trials = pd.DataFrame(trial_rows).astype({"outer_fold": "Int64"})

    oof = oof_table(X, folds, labels, p_stable)
    return TuningResult(
        oof=oof,
        evaluation=evaluate(oof, threshold),
        outer_folds=pd.DataFrame(outer_rows),
        trials=trials,
        best_params=dict(final.best_params),
        best_inner_score=float(final.best_value),
    )
