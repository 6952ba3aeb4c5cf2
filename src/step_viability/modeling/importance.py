"""Feature importance by four methods (paper section 2.7, plus SHAP), per feature and per
time series, from the fold forests of one cross-validation.

- ``mdi``: mean decrease in Gini impurity of the random forest, averaged over the K fold
  forests (each forest's vector sums to 1).
- ``extra_trees``: the same MDI from an ``ExtraTreesClassifier`` with the forest's
  hyper-parameters, fitted on the same K training splits, averaged.
- ``permutation``: on each held-out fold, the drop in ``importance.permutation_scoring``
  (one of the 8 metric names, default ``roc_auc``; a threshold metric is taken at
  ``metrics.threshold``) of that fold's forest when one column is shuffled, averaged over
  ``permutation_repeats`` shuffles and then over the K folds. Fitted on the training folds,
  permuted on the held-out fold: a feature the forest merely memorised scores about 0.
- ``shap``: mean |SHAP value| of the stable class (TreeExplainer, path-dependent, probability
  output) over a seeded draw of ``shap_sample_size`` rows, each explained by the forest that
  held it out.

Every method's raw scores r_j become percentages 100 · max(r_j, 0) / Σ_i max(r_i, 0): a
negative permutation score (shuffling helped, i.e. noise) counts as no importance; if no score
is positive every percentage is 0. Ranks are 1-based by decreasing percentage, ties broken by
column order. Columns are named ``<series>__<feature>`` (``Q3__mean``); the series is the part
before the first ``__`` (a name without ``__`` is its own series).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd
from joblib import Parallel, delayed
from sklearn.ensemble import RandomForestClassifier

from step_viability.modeling.cross_validation import (
    CrossValidationResult,
    as_labels,
    stable_probability,
)
from step_viability.modeling.estimators import make_extra_trees
from step_viability.modeling.metrics import classification_metrics
from step_viability.modeling.params import IMPORTANCE_METHODS, ImportanceMethod, ModelingParams

SERIES_SEPARATOR = "__"


@dataclass(frozen=True)
class ImportanceResult:
    """``table``: tidy, one row per (method, feature), columns ``method``, ``feature``,
    ``series``, ``importance`` (raw score), ``percent``, ``rank``.
    ``shap_values``: the stable-class SHAP values of the explained rows (index: row id,
    columns: features), for a SHAP summary plot beside ``X.loc[shap_values.index]``; empty when
    SHAP was not requested."""

    table: pd.DataFrame
    shap_values: pd.DataFrame


def series_of(feature: str) -> str:
    """``"PSW_x__hurst"`` → ``"PSW_x"``."""
    return feature.split(SERIES_SEPARATOR, 1)[0]


def _check_forests(X: pd.DataFrame, cv_result: CrossValidationResult) -> None:
    if not all(isinstance(e, RandomForestClassifier) for e in cv_result.estimators):
        raise TypeError("importance needs the fold estimators to be random forests")
    if any(columns != tuple(X.columns) for columns in cv_result.columns):
        raise ValueError("importance needs fold forests fitted on every column of X")


def _mdi(cv_result: CrossValidationResult) -> np.ndarray:
    return np.mean([forest.feature_importances_ for forest in cv_result.estimators], axis=0)


def _extra_trees_mdi(
    X: pd.DataFrame, labels: np.ndarray, folds: np.ndarray, params: ModelingParams, n_jobs: int
) -> np.ndarray:
    trees = make_extra_trees(params.model, n_jobs)
    return np.mean(
        [
            trees.fit(X.loc[folds != fold], labels[folds != fold]).feature_importances_
            for fold in np.unique(folds)
        ],
        axis=0,
    )


def _held_out_permutation(
    X: pd.DataFrame, labels: np.ndarray, cv_result: CrossValidationResult, params: ModelingParams,
    n_jobs: int = 1,
) -> np.ndarray:
    """Mean over folds k and repeats r of metric(held-out fold) − metric(held-out fold with
    column j shuffled). Shuffle r of column j on fold k is draw number j·R + r of
    ``default_rng(importance.seed + k)`` (R = ``permutation_repeats``), so the result does
    not depend on ``n_jobs``. All J·R shuffled copies of a fold (J columns) are predicted in
    one call, and the K folds run in ``n_jobs`` threads: the forest's per-call and per-tree
    Python overhead, which holds the GIL, is paid once per fold and overlaps with the other
    fold's tree traversal, which does not hold it. The copies are float32, the type the
    trees compare features in, so the predictions are those of the original columns.
    Memory: n_jobs · (rows / K) · J² · R float32 values, plus the row chunks
    ``stable_probability`` predicts (about 2 × 25 MB per fold at the paper's 8000 × 28).
    Measured side by side on the paper profile's statistical family: one call per column
    took 5.2 s on 1.2 cores, this 2.0–2.6 s on 1.7–1.8, with identical scores; one call per
    shuffle, as scikit-learn's ``permutation_importance`` makes, is slower still."""
    settings, threshold = params.importance, params.metrics.threshold

    def score(y_true: np.ndarray, p_stable: np.ndarray) -> float:
        return classification_metrics(y_true, p_stable, threshold)[settings.permutation_scoring]

    folds, repeats, n_columns = cv_result.folds, settings.permutation_repeats, X.shape[1]

    def fold_drops(fold: int) -> np.ndarray:
        forest = cv_result.estimators[fold]
        held_out = X[folds == fold]
        y_held_out, n_rows = labels[folds == fold], len(held_out)
        baseline = score(y_held_out, stable_probability(forest, held_out))
        rng = np.random.default_rng(settings.seed + fold)
        values = held_out.to_numpy(dtype=np.float32)
        shuffled = np.tile(values, (n_columns * repeats, 1))  # copy j·R + r: column j shuffled
        for j in range(n_columns):
            for r in range(repeats):
                start = (j * repeats + r) * n_rows
                shuffled[start:start + n_rows, j] = values[rng.permutation(n_rows), j]
        copies = pd.DataFrame(shuffled, columns=X.columns, copy=False)
        p_shuffled = stable_probability(forest, copies).reshape(n_columns, repeats, n_rows)
        return np.array([baseline - np.mean([score(y_held_out, p) for p in per_column])
                         for per_column in p_shuffled])

    drops = Parallel(n_jobs=n_jobs, require="sharedmem")(
        delayed(fold_drops)(fold) for fold in range(len(cv_result.estimators)))
    return np.mean(drops, axis=0)


def _held_out_shap(
    X: pd.DataFrame, cv_result: CrossValidationResult, params: ModelingParams
) -> pd.DataFrame:
    import shap  # imported here: it costs about 2 s and only this method needs it

    folds, sample_size = cv_result.folds, params.importance.shap_sample_size
    rng = np.random.default_rng(params.importance.seed)
    explained = np.zeros(len(X), dtype=bool)
    explained[rng.choice(len(X), size=min(sample_size or len(X), len(X)), replace=False)] = True
    values = np.empty((explained.sum(), X.shape[1]))
    fold_of_explained = folds[explained]
    for fold, forest in enumerate(cv_result.estimators):
        rows = explained & (folds == fold)
        if rows.any():
            per_class = shap.TreeExplainer(forest).shap_values(X.loc[rows])
            if per_class.ndim != 3:  # shap < 0.52 returns (rows, features, classes)
                raise RuntimeError(f"unexpected SHAP output shape {per_class.shape}")
            stable_column = list(forest.classes_).index(1)
            values[fold_of_explained == fold] = per_class[:, :, stable_column]
    return pd.DataFrame(values, index=X.index[explained], columns=X.columns)


def _ranked(method: str, columns: pd.Index, raw: np.ndarray) -> pd.DataFrame:
    positive = np.clip(raw, 0.0, None)
    total = positive.sum()
    percent = 100 * positive / total if total > 0 else np.zeros_like(positive)
    order = np.argsort(-percent, kind="stable")
    rank = np.empty(len(columns), dtype=int)
    rank[order] = np.arange(1, len(columns) + 1)
    return pd.DataFrame(
        {
            "method": method,
            "feature": columns,
            "series": [series_of(c) for c in columns],
            "importance": raw,
            "percent": percent,
            "rank": rank,
        }
    ).sort_values("rank", ignore_index=True)


def compute_importances(
    X: pd.DataFrame,
    y: pd.Series | np.ndarray,
    cv_result: CrossValidationResult,
    params: ModelingParams,
    n_jobs: int = 1,
    methods: Sequence[ImportanceMethod] = IMPORTANCE_METHODS,
    on_method: Callable[[str], None] | None = None,
) -> ImportanceResult:
    """Importance of every column of ``X`` by each of ``methods`` (module docstring), using
    the fold forests of ``cv_result`` — the result of cross-validating
    ``make_forest(params.model)`` on all columns of this same ``X``, ``y``. ``on_method``,
    when given, is called with each method's name once it is done (a progress bar)."""
    labels = as_labels(y)
    _check_forests(X, cv_result)
    tables, shap_values = [], pd.DataFrame(columns=X.columns)
    for method in methods:
        if method == "mdi":
            raw = _mdi(cv_result)
        elif method == "extra_trees":
            raw = _extra_trees_mdi(X, labels, cv_result.folds, params, n_jobs)
        elif method == "permutation":
            raw = _held_out_permutation(X, labels, cv_result, params, n_jobs)
        elif method == "shap":
            shap_values = _held_out_shap(X, cv_result, params)
            raw = shap_values.abs().mean(axis=0).to_numpy()
        else:
            raise ValueError(f"unknown importance method {method!r}; known: {IMPORTANCE_METHODS}")
        tables.append(_ranked(method, X.columns, raw))
        if on_method is not None:
            on_method(method)
    return ImportanceResult(table=pd.concat(tables, ignore_index=True), shap_values=shap_values)


def by_series(table: pd.DataFrame) -> pd.DataFrame:
    """Percent per (method, series), summed over the series' features (paper Figure 4): each
    method's percentages still total 100. Sorted by method, then decreasing percent."""
    totals = table.groupby(["method", "series"], sort=False, as_index=False)["percent"].sum()
    return totals.sort_values(
        ["method", "percent"], ascending=[True, False], kind="stable", ignore_index=True
    )


def top_k(table: pd.DataFrame, k: int) -> pd.DataFrame:
    """The k best-ranked features of every method (paper Figure 5), by method then rank."""
    best = table[table["rank"] <= k]
    return best.sort_values(["method", "rank"], kind="stable", ignore_index=True)


def top_features(table: pd.DataFrame, method: ImportanceMethod, k: int) -> tuple[str, ...]:
    """Names of the k best-ranked features of one method, best first."""
    rows = table[(table["method"] == method) & (table["rank"] <= k)]
    if rows.empty:
        raise ValueError(f"no importances for method {method!r}")
    return tuple(rows.sort_values("rank")["feature"])


def shap_table(shap_values: pd.DataFrame, X: pd.DataFrame) -> pd.DataFrame:
    """Tidy SHAP values for a summary plot: one row per (explained step, feature) with
    ``row_id``, ``feature``, ``shap`` (stable class) and the feature's ``value``."""
    def tidy(wide: pd.DataFrame, value_name: str) -> pd.DataFrame:
        return wide.rename_axis("row_id").reset_index().melt(
            id_vars="row_id", var_name="feature", value_name=value_name)

    return tidy(shap_values, "shap").merge(
        tidy(X.loc[shap_values.index, shap_values.columns], "value"),
        on=["row_id", "feature"], how="left", validate="one_to_one")
