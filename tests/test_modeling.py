"""Tests of step_viability.modeling on small synthetic feature tables (a few seconds each)."""

from __future__ import annotations

import re
import sys
import warnings
from collections import Counter
from pathlib import Path

import numpy as np
import optuna
import pandas as pd
import pytest
import yaml
from pydantic import ValidationError
from sklearn.ensemble import RandomForestClassifier
from sklearn.metrics import (
    average_precision_score,
    balanced_accuracy_score,
    confusion_matrix,
    f1_score,
    precision_score,
    recall_score,
    roc_auc_score,
    roc_curve,
)

from step_viability.modeling.ablation import PCA_ARM, ablate, n_steps
from step_viability.modeling.bootstrap import replicate_metrics
from step_viability.modeling.cross_validation import (
    assign_folds,
    cross_validate,
    stable_probability,
)
from step_viability.modeling.estimators import make_forest
from step_viability.modeling.importance import by_series, compute_importances, top_features, top_k
from step_viability.modeling.metrics import classification_metrics, evaluate, roc_points
from step_viability.modeling.params import IMPORTANCE_METHODS, METRIC_NAMES, ModelingParams
from step_viability.modeling.tuning import (
    family_seed,
    gain_over_default,
    trial_forest_params,
    tune,
    tuned_forest_params,
)

# shap's import trips a matplotlib PendingDeprecationWarning (shap 0.51's colour maps): not ours.
pytestmark = pytest.mark.filterwarnings("ignore::PendingDeprecationWarning:shap.*")

DOCS = Path(__file__).resolve().parents[1] / "docs" / "modeling.md"
SERIES = ("Q3", "CoM_y", "PSW_x", "PSW_y")
INFORMATIVE = "Q3__mean"


def small_params(**sections: dict) -> ModelingParams:
    """Few trees, few repeats, few SHAP rows; other sections at their defaults."""
    base = {
        "model": {"n_estimators": 20},
        "importance": {"permutation_repeats": 3, "shap_sample_size": 60},
    }
    for name, values in sections.items():
        base[name] = {**base.get(name, {}), **values}
    return ModelingParams.model_validate(base)


@pytest.fixture(scope="module")
def informative_table() -> tuple[pd.DataFrame, np.ndarray]:
    """300 steps × 12 features (4 series × 3 statistics); only ``Q3__mean`` carries signal.
    The index starts at 1000 so that row ids differ from positions."""
    rng = np.random.default_rng(42)
    columns = [f"{s}__{f}" for s in SERIES for f in ("mean", "max", "hurst")]
    X = pd.DataFrame(
        rng.normal(size=(300, len(columns))),
        columns=columns,
        index=pd.RangeIndex(1000, 1300, name="step_id"),
    )
    y = (X[INFORMATIVE] + 0.5 * rng.normal(size=300) > 0).astype(int).to_numpy()
    return X, y


@pytest.fixture(scope="module")
def forest_cv(informative_table):
    X, y = informative_table
    params = small_params()
    return cross_validate(X, y, make_forest(params.model), assign_folds(y, params.cv))


def sklearn_metrics(y_true: np.ndarray, p_stable: np.ndarray, threshold: float) -> dict:
    """The 8 metrics from scikit-learn's own functions, predicting stable iff p > threshold."""
    y_pred = (p_stable > threshold).astype(int)
    tn, fp, fn, tp = confusion_matrix(y_true, y_pred, labels=[0, 1]).ravel()
    return {
        "balanced_accuracy": balanced_accuracy_score(y_true, y_pred),
        "precision": precision_score(y_true, y_pred, zero_division=0),
        "recall": recall_score(y_true, y_pred, zero_division=0),
        "f1": f1_score(y_true, y_pred, zero_division=0),
        "specificity": tn / (tn + fp),
        "npv": tn / (tn + fn) if tn + fn else 0.0,
        "roc_auc": roc_auc_score(y_true, p_stable),
        "average_precision": average_precision_score(y_true, p_stable),
    }


# --- cross-validation ----------------------------------------------------------------------


def test_oof_holds_every_row_once_in_stratified_folds(informative_table, forest_cv):
    X, y = informative_table
    oof = forest_cv.oof
    assert list(oof.columns) == ["row_id", "fold", "y_true", "p_stable"]
    assert oof["row_id"].tolist() == X.index.tolist()  # every row once, in input order
    np.testing.assert_array_equal(oof["y_true"], y)
    assert oof["p_stable"].between(0, 1).all()
    counts = oof.groupby("fold").size()
    assert list(counts.index) == [0, 1, 2, 3, 4] and counts.tolist() == [60] * 5
    stable_per_fold = oof.groupby("fold")["y_true"].sum()
    assert stable_per_fold.max() - stable_per_fold.min() <= 1


def test_each_row_is_predicted_by_a_forest_fitted_on_the_other_folds(informative_table, forest_cv):
    X, y = informative_table
    params = small_params()
    folds = forest_cv.folds
    for fold in range(5):
        held_out = folds == fold
        # the same seed on exactly the other folds' rows rebuilds the same forest
        independent = make_forest(params.model).fit(X[~held_out], y[~held_out])
        np.testing.assert_array_equal(
            independent.predict_proba(X[held_out])[:, 1], forest_cv.oof["p_stable"][held_out]
        )


def test_cross_validation_is_reproducible_and_seeded(informative_table, forest_cv):
    X, y = informative_table
    params = small_params()
    again = cross_validate(X, y, make_forest(params.model), assign_folds(y, params.cv))
    pd.testing.assert_frame_equal(again.oof, forest_cv.oof)

    other_split = small_params(cv={"seed": 1})
    refolded = cross_validate(X, y, make_forest(params.model), assign_folds(y, other_split.cv))
    assert (refolded.oof["fold"] != forest_cv.oof["fold"]).mean() > 0.5

    other_forest = small_params(model={"random_state": 1})
    reseeded = cross_validate(X, y, make_forest(other_forest.model), assign_folds(y, params.cv))
    np.testing.assert_array_equal(reseeded.oof["fold"], forest_cv.oof["fold"])
    assert not np.allclose(reseeded.oof["p_stable"], forest_cv.oof["p_stable"])


def test_bad_inputs_are_rejected_with_the_reason(informative_table):
    X, y = informative_table
    params = small_params()
    folds = assign_folds(y, params.cv)
    with pytest.raises(ValueError, match="0 \\(unstable\\) and 1 \\(stable\\)"):
        assign_folds(y + 1, params.cv)
    with_nan = X.copy()
    with_nan.iloc[3, 2] = np.nan
    with pytest.raises(ValueError, match=re.escape(X.columns[2])):
        cross_validate(with_nan, y, make_forest(params.model), folds)


def test_threaded_forests_keep_the_warning_filters_whole(informative_table):
    """A forest on two threads, and two forests predicting at once, with a thread switch
    every microsecond: scikit-learn's per-task ``catch_warnings`` then interleaves, and
    unguarded it leaves ``warnings.filters`` empty (every later task then warns that
    ``delayed`` should be used with ``Parallel``). The tasks' own ``catch_warnings``
    (``check_array``'s) interleave too, so a lock around the wrapper alone still lost the
    filters now and then. Made by ``make_forest``, every filter stays and nothing warns."""
    X, y = informative_table
    interval = sys.getswitchinterval()
    sys.setswitchinterval(1e-6)
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            before = list(warnings.filters)
            for seed in range(8):
                forest = make_forest(small_params(model={"random_state": seed}).model, 2)
                stable_probability(forest.fit(X, y), X)
                assert set(before) <= set(warnings.filters)
    finally:
        sys.setswitchinterval(interval)
    assert not [w for w in caught if "sklearn.utils.parallel.delayed" in str(w.message)]


# --- metrics -------------------------------------------------------------------------------


@pytest.mark.parametrize("threshold", [0.5, 0.3, 0.7])
def test_metrics_equal_scikit_learn_on_the_oof_table(forest_cv, threshold):
    evaluation = evaluate(forest_cv.oof, threshold)
    oof = forest_cv.oof
    assert list(evaluation.metrics) == list(METRIC_NAMES)
    expected = sklearn_metrics(oof["y_true"].to_numpy(), oof["p_stable"].to_numpy(), threshold)
    assert evaluation.metrics == pytest.approx(expected, abs=1e-12)

    assert evaluation.fold_metrics["fold"].tolist() == [0, 1, 2, 3, 4]
    for _, row in evaluation.fold_metrics.iterrows():
        rows = oof[oof["fold"] == row["fold"]]
        fold_expected = sklearn_metrics(
            rows["y_true"].to_numpy(), rows["p_stable"].to_numpy(), threshold
        )
        assert row[list(METRIC_NAMES)].to_dict() == pytest.approx(fold_expected, abs=1e-12)


def test_threshold_half_reproduces_the_forest_predict_rule(informative_table, forest_cv):
    X, _ = informative_table
    # 20 fully grown trees give exact ties at 0.5: they must go to "unstable", as predict() does.
    oof = forest_cv.oof
    assert (oof["p_stable"] == 0.5).any()
    for fold, forest in enumerate(forest_cv.estimators):
        held_out = (oof["fold"] == fold).to_numpy()
        predicted_stable = oof.loc[held_out, "p_stable"].to_numpy() > 0.5
        np.testing.assert_array_equal(forest.predict(X[held_out]) == 1, predicted_stable)


def test_ranking_metrics_handle_ties_like_scikit_learn():
    rng = np.random.default_rng(0)
    y_true = rng.integers(0, 2, size=400)
    p_stable = np.round(0.3 * y_true + 0.7 * rng.random(400), 1)  # 11 values, heavy ties
    metrics = classification_metrics(y_true, p_stable)
    assert metrics["roc_auc"] == pytest.approx(roc_auc_score(y_true, p_stable), abs=1e-12)
    assert metrics["average_precision"] == pytest.approx(
        average_precision_score(y_true, p_stable), abs=1e-12
    )


def test_roc_points_equal_scikit_learn_roc_curve(forest_cv):
    oof = forest_cv.oof
    roc = evaluate(oof).roc
    fpr, tpr, thresholds = roc_curve(oof["y_true"], oof["p_stable"])
    np.testing.assert_allclose(roc["fpr"], fpr)
    np.testing.assert_allclose(roc["tpr"], tpr)
    np.testing.assert_allclose(roc["threshold"].iloc[1:], thresholds[1:])
    assert np.isfinite(roc["threshold"]).all()
    assert roc["threshold"].iloc[0] > oof["p_stable"].max()
    area = np.trapezoid(roc["tpr"], roc["fpr"])
    assert area == pytest.approx(roc_auc_score(oof["y_true"], oof["p_stable"]), abs=1e-12)


def test_degenerate_predictions_follow_the_zero_division_rule_silently():
    y_true = np.array([0, 1, 0, 1, 1])
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        nothing_stable = classification_metrics(y_true, np.full(5, 0.2))
        everything_stable = classification_metrics(y_true, np.full(5, 0.9))
        single_class = classification_metrics(np.ones(5, dtype=int), np.linspace(0.1, 0.9, 5))
    assert nothing_stable["precision"] == 0.0  # no predicted positive
    assert nothing_stable["recall"] == nothing_stable["f1"] == 0.0
    assert nothing_stable["specificity"] == 1.0 and nothing_stable["npv"] == pytest.approx(0.4)
    assert nothing_stable["balanced_accuracy"] == 0.5
    assert everything_stable["npv"] == 0.0  # no predicted negative
    assert everything_stable["precision"] == pytest.approx(0.6)
    assert np.isnan(single_class["roc_auc"]) and np.isnan(single_class["average_precision"])
    with pytest.raises(ValueError, match="both stable and unstable"):
        roc_points(np.ones(5, dtype=int), np.linspace(0.1, 0.9, 5))


# --- importance ----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def importances(informative_table, forest_cv):
    X, y = informative_table
    done = []
    result = compute_importances(X, y, forest_cv, small_params(), on_method=done.append)
    assert done == list(IMPORTANCE_METHODS)  # the progress hook, once per method, in order
    return result


def test_informative_feature_ranks_first_by_every_method(importances):
    table = importances.table
    assert set(table["method"]) == set(IMPORTANCE_METHODS)
    for method in IMPORTANCE_METHODS:
        rows = table[table["method"] == method]
        assert top_features(table, method, 1) == (INFORMATIVE,)
        assert rows["percent"].sum() == pytest.approx(100)
        assert sorted(rows["rank"]) == list(range(1, 13))
        assert rows.set_index("feature")["percent"][INFORMATIVE] > 30


def test_series_aggregation_sums_feature_percentages(importances):
    table, series = importances.table, by_series(importances.table)
    for method, rows in series.groupby("method"):
        assert rows["percent"].sum() == pytest.approx(100)
        assert rows.iloc[0]["series"] == "Q3"
        by_hand = table[table["method"] == method].groupby("series")["percent"].sum()
        assert rows.set_index("series")["percent"].to_dict() == pytest.approx(by_hand.to_dict())
    assert set(series["series"]) == set(SERIES)
    best = top_k(table, 3)
    assert best.groupby("method").size().tolist() == [3] * 4
    assert all(ranks.tolist() == [1, 2, 3] for _, ranks in best.groupby("method")["rank"])


@pytest.mark.parametrize("n_jobs", [1, 2])
def test_permutation_importance_is_measured_on_held_out_folds(
    informative_table, forest_cv, n_jobs
):
    """A plain loop (one prediction per shuffle, scikit-learn's ROC AUC) with the documented
    draws: shuffle r of column j on fold k is draw j·R + r of default_rng(seed + k), whether
    the folds run in one thread or two."""
    X, y = informative_table
    importances = compute_importances(X, y, forest_cv, small_params(), n_jobs,
                                      methods=["permutation"])
    settings = small_params().importance
    folds, repeats = forest_cv.folds, settings.permutation_repeats
    drops = np.zeros((5, X.shape[1]))
    for fold, forest in enumerate(forest_cv.estimators):
        held_out, y_held_out = X[folds == fold], y[folds == fold]
        baseline = roc_auc_score(y_held_out, forest.predict_proba(held_out)[:, 1])
        rng = np.random.default_rng(settings.seed + fold)
        for j, column in enumerate(X.columns):
            for _ in range(repeats):
                shuffled = held_out.copy()
                shuffled[column] = held_out[column].to_numpy()[rng.permutation(len(held_out))]
                p_shuffled = forest.predict_proba(shuffled)[:, 1]
                drops[fold, j] += (baseline - roc_auc_score(y_held_out, p_shuffled)) / repeats
    rows = importances.table[importances.table["method"] == "permutation"]
    raw = rows.set_index("feature")["importance"][X.columns]
    np.testing.assert_allclose(raw, drops.mean(axis=0), atol=1e-12)


def test_permutation_importance_is_the_same_in_one_thread_or_two(informative_table):
    """Bit for bit, with two-thread forests inside two fold threads (as the stage runs)."""
    X, y = informative_table
    params = small_params()
    threaded = cross_validate(X, y, make_forest(params.model, 2), assign_folds(y, params.cv))
    one, two = (compute_importances(X, y, threaded, params, n_jobs, methods=["permutation"])
                .table.set_index("feature")["importance"] for n_jobs in (1, 2))
    assert one.to_dict() == two.to_dict()


def test_shap_explains_each_sampled_row_with_its_held_out_forest(forest_cv, importances):
    import shap

    values = importances.shap_values
    assert values.shape == (60, 12) and values.index.is_unique
    oof = forest_cv.oof.set_index("row_id")
    for fold, forest in enumerate(forest_cv.estimators):
        rows = values.index[oof.loc[values.index, "fold"] == fold]
        base = shap.TreeExplainer(forest).expected_value[1]
        # TreeExplainer is exact: base value + row's SHAP values = that forest's P(stable).
        np.testing.assert_allclose(
            base + values.loc[rows].sum(axis=1), oof.loc[rows, "p_stable"], atol=1e-6
        )


# --- ablation ------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def low_variance_signal() -> tuple[pd.DataFrame, np.ndarray, list[str]]:
    """5 independent informative columns and 15 noise columns (5 latent factors, 3 noisy
    copies each). After standardisation the 5 leading principal axes are the noise factors
    (eigenvalues ≈ 3 against ≈ 1 for each informative column): the signal lies in the
    low-variance directions, so PCA-5 keeps most of the variance and none of the signal, while
    a correct top-5 selection keeps all of it. The informative columns have the larger raw
    scale, so a PCA that forgot to standardise would keep them and fail the test."""
    rng = np.random.default_rng(7)
    rows = 400
    informative = rng.normal(size=(rows, 5))
    factors = rng.normal(size=(rows, 5))
    noise = np.repeat(factors, 3, axis=1) + 0.2 * rng.normal(size=(rows, 15))
    y = (informative.sum(axis=1) + 0.5 * rng.normal(size=rows) > 0).astype(int)
    signal_names = [f"Q3__f{i}" for i in range(5)]
    X = pd.DataFrame(
        np.hstack([100 * informative, 0.01 * noise]),
        columns=signal_names + [f"CoM_y__f{i}" for i in range(15)],
    )
    return X, y, signal_names


def test_top5_beats_pca5_when_the_signal_has_low_variance(low_variance_signal):
    X, y, signal_names = low_variance_signal
    result = ablate(X, y, small_params(cv={"n_splits": 3}))
    assert list(result.arms) == [*IMPORTANCE_METHODS, PCA_ARM]
    assert list(result.metrics.columns) == list(METRIC_NAMES)
    for method in IMPORTANCE_METHODS:
        for features in result.arms[method].features:
            assert sorted(features) == signal_names
        assert result.metrics.loc[method, "roc_auc"] > result.metrics.loc[PCA_ARM, "roc_auc"] + 0.25
    assert result.metrics.loc[PCA_ARM, "roc_auc"] < 0.65
    assert min(result.pca_explained_variance) > 0.7
    selections = result.selections
    assert len(selections) == len(IMPORTANCE_METHODS) * 3 * 5
    # every arm is scored on the same folds as the full-feature forest
    folds = assign_folds(y, small_params(cv={"n_splits": 3}).cv)
    for arm in result.arms.values():
        np.testing.assert_array_equal(arm.cv.folds, folds)


def test_ablation_runs_the_same_in_parallel(low_variance_signal):
    X, y, _ = low_variance_signal
    params = small_params(cv={"n_splits": 3}, ablation={"methods": ["mdi", "permutation"]})
    steps = []
    serial = ablate(X, y, params, n_jobs=1, on_step=steps.append)
    parallel = ablate(X, y, params, n_jobs=2)
    pd.testing.assert_frame_equal(serial.metrics, parallel.metrics)
    pd.testing.assert_frame_equal(serial.selections, parallel.selections)
    # the progress hook: the rankings, then each arm as it is scored
    assert steps == ["rankings", "mdi", "permutation", PCA_ARM] and len(steps) == n_steps(params)


def test_full_data_selection_is_optimistic_and_nested_is_not():
    """Pure noise: any CV score above 0.5 is leakage. Ranking 200 noise columns on all rows
    picks the ones that happen to fit the held-out labels too."""
    nested, full_data = [], []
    for seed in range(3):
        rng = np.random.default_rng(seed)
        X = pd.DataFrame(rng.normal(size=(150, 200)), columns=[f"S{i}__x" for i in range(200)])
        y = rng.permutation(np.repeat([0, 1], 75))
        for selection, scores in (("nested", nested), ("full_data", full_data)):
            params = small_params(
                model={"n_estimators": 30}, ablation={"methods": ["mdi"], "selection": selection}
            )
            scores.append(ablate(X, y, params).metrics.loc["mdi", "roc_auc"])
    assert all(f > n for f, n in zip(full_data, nested, strict=True))
    assert np.mean(full_data) - np.mean(nested) > 0.08
    assert abs(np.mean(nested) - 0.5) < 0.07


def test_ablation_rejects_k_above_the_feature_count(informative_table):
    X, y = informative_table
    with pytest.raises(ValueError, match="ablation.k = 13"):
        ablate(X, y, small_params(ablation={"k": 13}))


# --- tuning --------------------------------------------------------------------------------


TINY_SEARCH = {"max_depth": [2, 8], "min_samples_leaf": [1, 10]}
# trials of 5 trees, 2 random start-up trials then TPE, no pruning unless a test asks
TINY_TUNING = {"n_trials": 4, "n_startup_trials": 2, "search_trees": 5, "pruning": False,
               "inner_splits": 2, "bootstrap": 200, "search_space": TINY_SEARCH}


def test_tuning_with_zero_trials_is_skipped(informative_table):
    X, y = informative_table
    calls = []
    assert tune(X, y, small_params(tuning={"n_trials": 0}), on_trial=calls.append) is None
    assert calls == []


def test_nested_tuning_scores_outer_folds_it_never_tuned_on(informative_table):
    X, y = informative_table
    params = small_params(cv={"n_splits": 3}, tuning=TINY_TUNING)
    calls = []
    result = tune(X, y, params, on_trial=calls.append, family="statistical")

    folds = assign_folds(y, params.cv)
    assert Counter(c["outer_fold"] for c in calls) == {0: 4, 1: 4, 2: 4, None: 4}
    for call in calls:
        expected_rows = (
            len(y) if call["outer_fold"] is None else (folds != call["outer_fold"]).sum()
        )
        assert call["n_rows"] == expected_rows  # a study never sees its outer fold
        assert call["value"] == pytest.approx(np.mean(call["inner_scores"]))
        assert len(call["inner_scores"]) == 2 and not call["pruned"]
        assert 2 <= call["params"]["max_depth"] <= 8 and "n_estimators" not in call["params"]

    np.testing.assert_array_equal(result.oof["fold"], folds)
    assert result.oof["row_id"].tolist() == X.index.tolist()
    assert result.evaluation.metrics == evaluate(result.oof).metrics
    for _, outer in result.outer_folds.iterrows():
        rows = result.oof[result.oof["fold"] == outer["fold"]]
        assert outer["held_out_score"] == pytest.approx(roc_auc_score(rows.y_true, rows.p_stable))
        trials = result.trials[result.trials["outer_fold"] == outer["fold"]]
        assert outer["best_inner_score"] == trials["value"].max()
        assert outer["max_depth"] == trials.loc[trials["value"].idxmax(), "max_depth"]
    final = result.trials[result.trials["outer_fold"].isna()]
    assert result.best_inner_score == final["value"].max()
    assert len(result.trials) == 16
    # the tuned forest grows model.n_estimators trees, not the trials' search_trees
    assert tuned_forest_params(params, result.best_params).n_estimators == 20
    assert trial_forest_params(params, result.best_params).n_estimators == 5

    again = tune(X, y, params, family="statistical")
    pd.testing.assert_frame_equal(again.trials, result.trials)  # seeded sampler


def test_each_family_has_its_own_stable_tpe_seed(informative_table):
    """The seed is a hash of tuning.seed and the family's name, not of Python's salted
    ``hash``: fixed numbers, distinct per family and per tuning.seed; so two families draw
    different start-up trials where they used to draw the same ones."""
    assert family_seed(0, "statistical") == 2064919993
    assert family_seed(0, "temporal") == 3310795170
    names = ["statistical", "temporal", "advanced", "initial", "statistical2"]
    assert len({family_seed(0, name) for name in names}) == len(names)
    assert family_seed(1, "statistical") != family_seed(0, "statistical")

    X, y = informative_table
    params = small_params(cv={"n_splits": 3}, tuning=TINY_TUNING)
    first, second = (tune(X, y, params, family=name) for name in ("statistical", "temporal"))
    assert first.seed == family_seed(0, "statistical")
    start_up = ["max_depth", "min_samples_leaf", "max_features"]
    drawn = [result.trials.loc[result.trials["trial"] < 2, start_up].to_numpy()
             for result in (first, second)]
    assert not np.array_equal(*drawn)


def test_trials_after_the_start_up_are_drawn_by_tpe(informative_table, monkeypatch):
    """TPE hands the first n_startup_trials to its random sampler and samples the rest
    itself: counting the random sampler's draws shows how many trials TPE drew."""
    random_draws = Counter()
    independent = optuna.samplers.RandomSampler.sample_independent

    def counted(self, study, trial, name, distribution):
        random_draws[trial.number] += 1
        return independent(self, study, trial, name, distribution)

    monkeypatch.setattr(optuna.samplers.RandomSampler, "sample_independent", counted)
    params = small_params(cv={"n_splits": 2}, tuning={**TINY_TUNING, "n_trials": 7,
                                                      "n_startup_trials": 3})
    X, y = informative_table
    result = tune(X, y, params, family="statistical")
    n_studies, n_params = 3, 4     # 2 outer folds and the all-rows study; 4 searched
    assert len(result.trials) == n_studies * 7
    # random draws for trials 0-2 of every study only; trials 3-6 (4 per study) are TPE's
    assert set(random_draws) == {0, 1, 2}
    assert sum(random_draws.values()) == n_studies * 3 * n_params
    assert (result.trials["trial"] >= 3).sum() == n_studies * 4


def test_the_median_pruner_stops_weak_trials_after_an_inner_fold(informative_table):
    """With pruning, no start-up trial is pruned, a pruned trial ran fewer than every inner
    fold, its value is NaN in the table and the study's best is a completed trial."""
    params = small_params(cv={"n_splits": 2}, tuning={
        **TINY_TUNING, "n_trials": 14, "n_startup_trials": 3, "inner_splits": 3,
        "pruning": True})
    X, y = informative_table
    calls = []
    result = tune(X, y, params, on_trial=calls.append, family="statistical")
    pruned = [c for c in calls if c["pruned"]]
    assert pruned, "no trial was pruned"
    assert all(c["trial"] >= 3 and len(c["inner_scores"]) < 3 for c in pruned)
    assert all(len(c["inner_scores"]) == 3 for c in calls if not c["pruned"])
    assert result.trials.loc[result.trials["pruned"], "value"].isna().all()
    assert result.trials["pruned"].sum() == len(pruned)
    assert result.outer_folds["best_inner_score"].notna().all()


def test_the_gain_over_the_default_forest_is_paired_on_the_same_rows():
    """A fixture with known scores: tuned ranks every pair right (ROC AUC 1), default half
    of them (0.5). The gain is 0.5, its replicates are 1 minus the default's replicates
    drawn from the same rows (so the interval is theirs mirrored), and equal scores gain
    exactly 0 with a [0, 0] interval (an unpaired bootstrap would give a wide one)."""
    y = np.array([1, 1, 0, 0] * 10)
    tuned = np.array([0.9, 0.8, 0.1, 0.2] * 10)
    default = np.array([0.9, 0.1, 0.8, 0.2] * 10)
    gain = gain_over_default(y, tuned, default, 0.5, n_boot=500, seed=3)
    auc = gain["roc_auc"]
    assert (auc["tuned"], auc["default"], auc["gain"]) == (1.0, 0.5, 0.5)
    replicates = replicate_metrics(y, default, 0.5, 500, 3)["roc_auc"]
    low, high = np.quantile(1.0 - replicates, [0.025, 0.975])
    assert auc["gain_ci95"] == pytest.approx([low, high])
    assert auc["verdict"] == "gain" and low > 0.2
    # balanced accuracy at 0.5: tuned 1.0, default 0.5 (one of two per class right)
    assert gain["balanced_accuracy"]["gain"] == pytest.approx(0.5)

    same = gain_over_default(y, default, default, 0.5, n_boot=500, seed=3)
    assert all(g["gain"] == 0 and g["gain_ci95"] == [0.0, 0.0] and g["verdict"] == "none"
               for g in same.values())
    worse = gain_over_default(y, default, tuned, 0.5, n_boot=500, seed=3)
    assert worse["roc_auc"]["verdict"] == "loss"


def test_tuning_compares_with_the_default_forest_on_the_same_folds(informative_table):
    """The default OOF predictions are those of train@<family> (the default forest
    cross-validated on the outer folds), and the gain is computed from them."""
    X, y = informative_table
    params = small_params(cv={"n_splits": 3}, tuning=TINY_TUNING)
    result = tune(X, y, params, family="statistical")
    folds = assign_folds(y, params.cv)
    trained = cross_validate(X, y, make_forest(params.model), folds).oof
    pd.testing.assert_frame_equal(result.default_oof, trained)
    expected = gain_over_default(y, result.oof["p_stable"].to_numpy(),
                                 trained["p_stable"].to_numpy(), 0.5, 200, 0)
    assert result.gain == expected


# --- parameters ----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("sections", "named"),
    [
        ({"model": {"n_estimators": 0}}, "model.n_estimators"),
        ({"model": {"n_estimatorz": 10}}, "model.n_estimatorz"),
        ({"model": {"max_features": "cube"}}, "model.max_features"),
        ({"cv": {"n_splits": 1}}, "cv.n_splits"),
        ({"metrics": {"threshold": 1.5}}, "metrics.threshold"),
        ({"importance": {"permutation_scoring": "auc"}}, "importance.permutation_scoring"),
        ({"ablation": {"methods": ["mdi", "lasso"]}}, "ablation.methods"),
        ({"ablation": {"selection": "peeking"}}, "ablation.selection"),
        ({"tuning": {"n_trials": -1}}, "tuning.n_trials"),
        ({"tuning": {"search_space": {"max_depth": [8, 2]}}}, "tuning.search_space.max_depth"),
        ({"tuning": {"n_trials": 10, "n_startup_trials": 10}}, "tuning.n_trials (10)"),
        ({"tuning": {"search_space": {"n_estimators": [5, 9]}}}, "tuning.search_trees"),
        ({"modle": {}}, "modle"),
    ],
)
def test_bad_parameters_are_rejected_by_name(sections, named):
    with pytest.raises(ValidationError, match=re.escape(named)):
        ModelingParams.model_validate(sections)


def test_documented_defaults_are_the_code_defaults():
    block = re.search(r"```yaml\n(.*?)```", DOCS.read_text(), re.DOTALL).group(1)
    assert ModelingParams.model_validate(yaml.safe_load(block)) == ModelingParams()


def test_stable_probability_is_bitwise_reproducible_with_threads() -> None:
    """A threaded forest's predict_proba sums trees in thread-finishing order (last-bit
    noise on impure leaves); stable_probability must equal the single-threaded sum every
    time, and leave the forest's n_jobs as it was."""
    rng = np.random.default_rng(0)
    X = pd.DataFrame(rng.normal(size=(600, 6)))
    y = (X[0] + rng.normal(size=600) > 0).astype(int)
    settings = {"n_estimators": 200, "min_samples_leaf": 5, "max_features": 0.5,
                "random_state": 0}
    threaded = RandomForestClassifier(**settings, n_jobs=2).fit(X, y)
    single = RandomForestClassifier(**settings, n_jobs=1).fit(X, y).predict_proba(X)[:, 1]
    for _ in range(10):
        assert np.array_equal(stable_probability(threaded, X), single)
    assert threaded.n_jobs == 2
