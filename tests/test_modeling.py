"""Tests of step_viability.modeling on small synthetic feature tables (a few seconds each)."""

from __future__ import annotations

import re
import warnings
from collections import Counter
from pathlib import Path

import numpy as np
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

from step_viability.modeling.ablation import PCA_ARM, ablate
from step_viability.modeling.cross_validation import (
    assign_folds,
    cross_validate,
    stable_probability,
)
from step_viability.modeling.estimators import make_forest
from step_viability.modeling.importance import by_series, compute_importances, top_features, top_k
from step_viability.modeling.metrics import (
    METRIC_NAMES,
    classification_metrics,
    evaluate,
    roc_points,
)
from step_viability.modeling.params import IMPORTANCE_METHODS, ModelingParams
from step_viability.modeling.tuning import tune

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
    return compute_importances(X, y, forest_cv, small_params())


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
    serial, parallel = ablate(X, y, params, n_jobs=1), ablate(X, y, params, n_jobs=2)
    pd.testing.assert_frame_equal(serial.metrics, parallel.metrics)
    pd.testing.assert_frame_equal(serial.selections, parallel.selections)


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


TINY_SEARCH = {"n_estimators": [5, 15], "max_depth": [2, 8], "min_samples_leaf": [1, 10]}


def test_tuning_with_zero_trials_is_skipped(informative_table):
    X, y = informative_table
    calls = []
    assert tune(X, y, small_params(tuning={"n_trials": 0}), on_trial=calls.append) is None
    assert calls == []


def test_nested_tuning_scores_outer_folds_it_never_tuned_on(informative_table):
    X, y = informative_table
    params = small_params(
        cv={"n_splits": 3},
        tuning={"n_trials": 3, "inner_splits": 2, "search_space": TINY_SEARCH},
    )
    calls = []
    result = tune(X, y, params, on_trial=calls.append)

    folds = assign_folds(y, params.cv)
    assert Counter(c["outer_fold"] for c in calls) == {0: 3, 1: 3, 2: 3, None: 3}
    for call in calls:
        expected_rows = (
            len(y) if call["outer_fold"] is None else (folds != call["outer_fold"]).sum()
        )
        assert call["n_rows"] == expected_rows  # a study never sees its outer fold
        assert call["value"] == pytest.approx(np.mean(call["inner_scores"]))
        assert len(call["inner_scores"]) == 2
        assert 5 <= call["params"]["n_estimators"] <= 15 and 2 <= call["params"]["max_depth"] <= 8

    np.testing.assert_array_equal(result.oof["fold"], folds)
    assert result.oof["row_id"].tolist() == X.index.tolist()
    assert result.evaluation.metrics == evaluate(result.oof).metrics
    for _, outer in result.outer_folds.iterrows():
        rows = result.oof[result.oof["fold"] == outer["fold"]]
        assert outer["held_out_score"] == pytest.approx(roc_auc_score(rows.y_true, rows.p_stable))
        trials = result.trials[result.trials["outer_fold"] == outer["fold"]]
        assert outer["best_inner_score"] == trials["value"].max()
        assert outer["n_estimators"] == trials.loc[trials["value"].idxmax(), "n_estimators"]
    final = result.trials[result.trials["outer_fold"].isna()]
    assert result.best_inner_score == final["value"].max()
    assert len(result.trials) == 12

    again = tune(X, y, params)
    pd.testing.assert_frame_equal(again.trials, result.trials)  # seeded sampler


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
