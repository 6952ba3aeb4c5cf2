"""Hyper-parameter tuning of the forest with Optuna inside nested cross-validation, and the
tuned forest's gain over the default one.

Layout (K = ``cv.n_splits`` outer folds, J = ``tuning.inner_splits`` inner folds, s = the
family's seed, :func:`family_seed`):

    for each outer fold f (the same folds as the untuned forest):
        study f (TPE, seed s + f) on the rows outside f only, ``tuning.n_trials`` trials:
            the first ``tuning.n_startup_trials`` drawn at random, the others by TPE;
            each trial = the mean ``tuning.scoring`` of J inner folds of those rows
            (one of the 8 metric names; a threshold metric at ``metrics.threshold``),
            pruned after inner fold j when its running mean is below the median of the
            earlier trials' at j (``tuning.pruning``; not during the start-up trials)
        refit the best trial's forest on all rows outside f → p_stable of fold f's rows
    nested score = the 8 metrics of these outer OOF predictions

The outer rows never reach the study that tunes the model predicting them, so the nested
score estimates what tuning-then-training delivers on new steps; the best inner score of a
study is optimistic (it is a maximum over trials) and is reported only for comparison. A last
study (seed s + K) on all rows picks ``best_params``, the forest to deploy.

**Seeds.** ``family_seed(tuning.seed, family)`` is a hash of both (SHA-256, not Python's
salted ``hash``), the same in every run and on every machine, and different for different
families: each family's studies draw their own start-up trials instead of every family (and
every profile) drawing the same ones.

**Cheaper trials.** A trial's forest grows ``tuning.search_trees`` trees (50); the refitted
forests grow ``model.n_estimators``. ``n_estimators`` is searched only when
``tuning.search_space.n_estimators`` is set (``search_trees`` must then be null).

Searched: ``max_depth`` (uniform integer), ``min_samples_leaf`` (log-uniform integer),
``max_features`` (uniform fraction), ``class_weight`` (categorical) and, when set,
``n_estimators``, within ``tuning.search_space``; the other forest parameters stay as in
``model``.

**Gain over the default forest.** The default forest (``model``) is cross-validated on the
same outer folds (its OOF predictions are train@<family>'s). :func:`gain_over_default` gives,
for the bootstrap's metrics, tuned − default on the pooled outer OOF predictions with a
paired stratified bootstrap interval: both forests' metrics on the same resampled rows
(``modeling.bootstrap``, ``tuning.bootstrap`` replicates, seed ``tuning.seed``), so the
interval is that of the difference, not of two independent scores.

``on_trial``, when given, is called after every trial of every study with a plain dict —
``outer_fold`` (None for the all-rows study), ``trial`` (0-based number in its study),
``n_trials`` (of the study), ``n_rows`` (rows the study tunes on), ``scoring``, ``value``
(mean inner score; for a pruned trial, the mean of the folds it ran), ``pruned``,
``inner_scores``, ``params``, ``duration_s`` — e.g. to log each trial or show progress.
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import optuna
import pandas as pd
from sklearn.base import clone

from step_viability.modeling.bootstrap import INTERVAL_METRICS, replicate_metrics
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
VERDICTS = {"gain": "tuning pays", "loss": "tuning costs",
            "none": "no clear gain: the interval holds 0"}  # gain_over_default's verdicts in words


@dataclass(frozen=True)
class TuningResult:
    """``oof``/``evaluation``: outer OOF predictions of the tuned procedure and their 8 metrics
    (the nested, reportable score). ``default_oof``: the default forest's OOF predictions on
    the same folds; ``gain``: :func:`gain_over_default` of the two. ``outer_folds``: per
    outer fold ``fold``, ``n_rows``, ``best_inner_score``, ``held_out_score`` (same metric, on
    the outer fold) and the best parameters. ``trials``: every trial of every study
    (``outer_fold`` is <NA> for the all-rows study; ``pruned``; ``value`` NaN for a pruned
    trial). ``best_params``/``best_inner_score``: the all-rows study's choice. ``seed``: the
    family's TPE seed."""

    oof: pd.DataFrame
    evaluation: Evaluation
    default_oof: pd.DataFrame
    gain: dict[str, Any]
    outer_folds: pd.DataFrame
    trials: pd.DataFrame
    best_params: dict[str, Any]
    best_inner_score: float
    seed: int


def family_seed(seed: int, family: str) -> int:
    """The TPE seed of ``family``'s studies: the first 4 bytes of SHA-256 of
    ``"<seed>/<family>"`` as an unsigned integer (stable across runs and machines)."""
    digest = hashlib.sha256(f"{seed}/{family}".encode()).digest()
    return int.from_bytes(digest[:4], "big")


def _suggest(trial: optuna.Trial, params: ModelingParams) -> dict[str, Any]:
    space = params.tuning.search_space
    suggested: dict[str, Any] = {}
    if space.n_estimators is not None:
        suggested["n_estimators"] = trial.suggest_int("n_estimators", *space.n_estimators)
    return {
        **suggested,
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


def trial_forest_params(params: ModelingParams, tuned: dict[str, Any]) -> ForestParams:
    """The forest of a trial: :func:`tuned_forest_params` with ``tuning.search_trees`` trees
    (when set)."""
    trees = params.tuning.search_trees
    return tuned_forest_params(params, tuned if trees is None
                               else {**tuned, "n_estimators": trees})


def make_study(params: ModelingParams, seed: int) -> optuna.Study:
    """A maximising study: TPE seeded ``seed`` with ``tuning.n_startup_trials`` random
    start-up trials, and (``tuning.pruning``) a median pruner that waits for as many
    trials and prunes from the first inner fold on."""
    tuning = params.tuning
    pruner = (optuna.pruners.MedianPruner(n_startup_trials=tuning.n_startup_trials,
                                          n_warmup_steps=0)
              if tuning.pruning else optuna.pruners.NopPruner())
    return optuna.create_study(
        direction="maximize", pruner=pruner,
        sampler=optuna.samplers.TPESampler(seed=seed, n_startup_trials=tuning.n_startup_trials))


def _run_study(
    X: pd.DataFrame,
    labels: np.ndarray,
    params: ModelingParams,
    n_jobs: int,
    seed: int,
    outer_fold: int | None,
    on_trial: TrialCallback | None,
    groups: np.ndarray | None = None,
) -> optuna.Study:
    tuning, threshold = params.tuning, params.metrics.threshold
    inner_cv = CrossValidationParams(n_splits=tuning.inner_splits, seed=tuning.seed,
                                     groups=params.cv.groups, block_size=params.cv.block_size)
    inner_folds = assign_folds(labels, inner_cv, groups)

    def objective(trial: optuna.Trial) -> float:
        forest = make_forest(trial_forest_params(params, _suggest(trial, params)), n_jobs)
        scores: list[float] = []
        for fold in range(tuning.inner_splits):
            train, held_out = inner_folds != fold, inner_folds == fold
            fitted = clone(forest).fit(X[train], labels[train])
            p_stable = stable_probability(fitted, X[held_out])
            scores.append(classification_metrics(labels[held_out], p_stable,
                                                 threshold)[tuning.scoring])
            trial.set_user_attr("inner_scores", list(scores))
            trial.report(float(np.mean(scores)), fold)
            if fold < tuning.inner_splits - 1 and trial.should_prune():
                raise optuna.TrialPruned()
        return float(np.mean(scores))

    def report(study: optuna.Study, trial: optuna.trial.FrozenTrial) -> None:
        scores = trial.user_attrs.get("inner_scores", [])
        on_trial(
            {
                "outer_fold": outer_fold,
                "trial": trial.number,
                "n_trials": tuning.n_trials,
                "n_rows": len(X),
                "scoring": tuning.scoring,
                "value": float(np.mean(scores)),
                "pruned": trial.state == optuna.trial.TrialState.PRUNED,
                "inner_scores": list(scores),
                "params": dict(trial.params),
                "duration_s": trial.duration.total_seconds(),
            }
        )

    study = make_study(params, seed)
    study.optimize(objective, n_trials=tuning.n_trials, callbacks=[report] if on_trial else None)
    return study


def _trial_rows(study: optuna.Study, outer_fold: int | None) -> list[dict[str, Any]]:
    complete = optuna.trial.TrialState.COMPLETE
    return [
        {"outer_fold": outer_fold, "trial": t.number,
         "value": t.value if t.state == complete else np.nan,
         "pruned": t.state == optuna.trial.TrialState.PRUNED, **t.params}
        for t in study.trials
    ]


def gain_over_default(y_true: np.ndarray, p_tuned: np.ndarray, p_default: np.ndarray,
                      threshold: float, n_boot: int, seed: int,
                      level: float = 0.95) -> dict[str, dict[str, Any]]:
    """Per metric of ``bootstrap.INTERVAL_METRICS``: ``tuned``, ``default``, ``gain`` (tuned
    − default, on the same rows) and ``gain_ci95``, the ``level`` percentile interval of the
    gain over ``n_boot`` paired stratified bootstrap replicates (both forests scored on the
    same resampled rows: the same seed draws the same multiplicities for both), and
    ``verdict``: ``gain`` when the interval lies above 0, ``loss`` below, else ``none``."""
    y = np.asarray(y_true).astype(int)
    tuned = replicate_metrics(y, p_tuned, threshold, n_boot, seed)
    default = replicate_metrics(y, p_default, threshold, n_boot, seed)
    point_tuned = classification_metrics(y, p_tuned, threshold)
    point_default = classification_metrics(y, p_default, threshold)
    alpha = 1.0 - level
    out: dict[str, dict[str, Any]] = {}
    for name in INTERVAL_METRICS:
        low, high = (float(v) for v in np.quantile(tuned[name] - default[name],
                                                   [alpha / 2, 1 - alpha / 2]))
        out[name] = {"tuned": float(point_tuned[name]), "default": float(point_default[name]),
                     "gain": float(point_tuned[name] - point_default[name]),
                     "gain_ci95": [low, high],
                     "verdict": "gain" if low > 0 else "loss" if high < 0 else "none"}
    return out


def tune(
    X: pd.DataFrame,
    y: pd.Series | np.ndarray,
    params: ModelingParams,
    n_jobs: int = 1,
    on_trial: TrialCallback | None = None,
    groups: np.ndarray | None = None,
    family: str = "",
) -> TuningResult | None:
    """Nested-CV tuning (module docstring) with the seed of ``family``
    (:func:`family_seed`); ``None`` when ``tuning.n_trials`` is 0. ``groups`` (one per row)
    when ``cv.groups`` is set: the outer and the inner folds then keep every group whole."""
    tuning = params.tuning
    if tuning.n_trials == 0:
        return None
    labels = as_labels(y)
    check_feature_table(X, labels.size)
    scoring, threshold = tuning.scoring, params.metrics.threshold
    seed = family_seed(tuning.seed, family)
    folds = assign_folds(labels, params.cv, groups)
    p_stable = np.empty(labels.size)
    outer_rows, trial_rows = [], []
    for fold in range(params.cv.n_splits):
        train, held_out = folds != fold, folds == fold
        study = _run_study(X[train], labels[train], params, n_jobs, seed + fold, fold, on_trial,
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

    final = _run_study(X, labels, params, n_jobs, seed + params.cv.n_splits, None, on_trial,
                       groups)
    trial_rows += _trial_rows(final, None)
    trials = pd.DataFrame(trial_rows).astype({"outer_fold": "Int64"})

    oof = oof_table(X, folds, labels, p_stable)
    default_oof = cross_validate(X, labels, make_forest(params.model, n_jobs), folds).oof
    return TuningResult(
        oof=oof,
        evaluation=evaluate(oof, threshold),
        default_oof=default_oof,
        gain=gain_over_default(labels, p_stable, default_oof["p_stable"].to_numpy(), threshold,
                               tuning.bootstrap, tuning.seed),
        outer_folds=pd.DataFrame(outer_rows),
        trials=trials,
        best_params=dict(final.best_params),
        best_inner_score=float(final.best_value),
        seed=seed,
    )
