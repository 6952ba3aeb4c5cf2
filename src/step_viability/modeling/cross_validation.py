"""Stratified K-fold cross-validation with out-of-fold (OOF) stable-class probabilities.

Labels: 1 = stable (the positive class), 0 = unstable. Every row is held out exactly once;
its ``p_stable`` comes from the estimator fitted on the other K − 1 folds. The fold of each
row depends only on the labels, ``cv.n_splits`` and ``cv.seed`` (and, with ``cv.groups``,
the groups of ``modeling.groups``), so two calls with the same parameters split identically
and every arm of an experiment (full set, top-k, PCA, tuned) is scored on the same folds.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd
from joblib import Parallel, delayed
from sklearn.base import ClassifierMixin, clone
from sklearn.model_selection import StratifiedGroupKFold, StratifiedKFold

from step_viability.modeling.params import CrossValidationParams

OOF_COLUMNS = ("row_id", "fold", "y_true", "p_stable")


@dataclass(frozen=True)
class CrossValidationResult:
    """``oof``: one row per input row, in input order, with columns ``row_id`` (the feature
    table's index), ``fold`` (0..K−1, the fold that held the row out), ``y_true`` and
    ``p_stable``. ``estimators[k]`` is the estimator fitted without fold k, on the columns
    ``columns[k]``."""

    oof: pd.DataFrame
    estimators: tuple[ClassifierMixin, ...]
    columns: tuple[tuple[str, ...], ...]

    @property
    def folds(self) -> np.ndarray:
        return self.oof["fold"].to_numpy()


def as_labels(y: pd.Series | np.ndarray) -> np.ndarray:
    """The labels as an int array, checked to be 0/1 with both classes present."""
    labels = np.asarray(y)
    values = set(np.unique(labels).tolist())
    if not values <= {0, 1} or len(values) < 2:
        raise ValueError(f"labels must be 0 (unstable) and 1 (stable), both present; got {values}")
    return labels.astype(int)


def check_feature_table(X: pd.DataFrame, n_labels: int) -> None:
    """Fail early, naming the culprit, on a table the estimators would reject or misuse."""
    if len(X) != n_labels:
        raise ValueError(f"{len(X)} feature rows but {n_labels} labels")
    if not X.index.is_unique:
        raise ValueError("the feature table's index (the row id) has duplicates")
    if not X.columns.is_unique:
        raise ValueError("the feature table has duplicate column names")
    not_numeric = [c for c in X.columns if not pd.api.types.is_numeric_dtype(X[c])]
    if not_numeric:
        raise ValueError(f"non-numeric feature columns: {not_numeric}")
    not_finite = X.columns[~np.isfinite(X.to_numpy(dtype=float)).all(axis=0)].tolist()
    if not_finite:
        raise ValueError(f"feature columns with NaN or infinite values: {not_finite}")


def assign_folds(y: pd.Series | np.ndarray, cv: CrossValidationParams,
                 groups: np.ndarray | None = None) -> np.ndarray:
    """Fold index (0..K−1) of every row: shuffled stratified K-fold seeded by ``cv.seed``, so
    each fold keeps the stable fraction of the whole table (to within one row).

    With ``cv.groups`` other than ``none``, ``groups`` (one integer per row,
    ``modeling.groups.state_groups``) is required and the split is scikit-learn's
    ``StratifiedGroupKFold`` (shuffled, seeded by ``cv.seed``): every group lies in one fold,
    and the folds' stable fractions are kept as close to the table's as whole groups allow.
    """
    labels = as_labels(y)
    if (cv.groups == "none") != (groups is None):
        raise ValueError(f"cv.groups is {cv.groups!r}: "
                         + ("pass no groups" if cv.groups == "none"
                            else "pass the group of every row (modeling.groups)"))
    folds = np.empty(labels.size, dtype=int)
    if groups is None:
        splits = StratifiedKFold(n_splits=cv.n_splits, shuffle=True, random_state=cv.seed
                                 ).split(np.zeros(labels.size), labels)
    else:
        groups = np.asarray(groups)
        if groups.shape != labels.shape:
            raise ValueError(f"{groups.size} groups for {labels.size} rows")
        n_groups = len(np.unique(groups))
        if n_groups < cv.n_splits:
            raise ValueError(f"cv.groups {cv.groups!r} gives {n_groups} groups, fewer than "
                             f"cv.n_splits ({cv.n_splits})")
        splits = StratifiedGroupKFold(n_splits=cv.n_splits, shuffle=True, random_state=cv.seed
                                      ).split(np.zeros(labels.size), labels, groups)
    for fold, (_, held_out) in enumerate(splits):
        folds[held_out] = fold
    return folds


def stable_probability(estimator: ClassifierMixin, X: pd.DataFrame) -> np.ndarray:
    """P(stable) from a fitted binary classifier, whatever the order of its ``classes_``.

    Reproducible to the bit: a forest with ``n_jobs > 1`` sums its trees' probabilities in
    the order its threads finish, so an average over impure leaves changes in the last bit
    from call to call (enough to break ROC AUC ties differently). Here each row's trees are
    summed on one thread, in tree order, and the threads share out the rows instead.
    """
    stable_column = list(estimator.classes_).index(1)
    thread_params = {k: v for k, v in estimator.get_params().items()
                     if k.endswith("n_jobs") and v not in (None, 1)}
    if not thread_params or len(X) < 2:
        return estimator.predict_proba(X)[:, stable_column]
    n_threads = max(v if v > 0 else (os.cpu_count() or 1) for v in thread_params.values())
    estimator.set_params(**dict.fromkeys(thread_params, 1))
    try:
        chunks = [c for c in np.array_split(np.arange(len(X)), n_threads) if c.size]
        parts = Parallel(n_jobs=len(chunks), prefer="threads")(
            delayed(estimator.predict_proba)(X.iloc[c]) for c in chunks)
    finally:
        estimator.set_params(**thread_params)
    return np.concatenate(parts)[:, stable_column]


def oof_table(
    X: pd.DataFrame, folds: np.ndarray, labels: np.ndarray, p_stable: np.ndarray
) -> pd.DataFrame:
    """The tidy OOF table (:data:`OOF_COLUMNS`), one row per row of ``X``, in its order."""
    columns = (X.index.to_numpy(), folds, labels, p_stable)
    return pd.DataFrame(dict(zip(OOF_COLUMNS, columns, strict=True)))


def cross_validate(
    X: pd.DataFrame,
    y: pd.Series | np.ndarray,
    estimator: ClassifierMixin,
    folds: np.ndarray,
    columns_per_fold: Sequence[Sequence[str]] | None = None,
) -> CrossValidationResult:
    """Fit a clone of ``estimator`` on each training split of ``folds`` (from
    :func:`assign_folds`) and predict ``p_stable`` on the held-out fold.

    ``columns_per_fold[k]`` restricts fold k's estimator to those columns (a feature selection
    made on fold k's training rows); by default every fold uses every column.
    """
    labels = as_labels(y)
    check_feature_table(X, labels.size)
    n_folds = int(folds.max()) + 1
    if columns_per_fold is None:
        columns_per_fold = [tuple(X.columns)] * n_folds
    if len(columns_per_fold) != n_folds:
        raise ValueError(f"{len(columns_per_fold)} column lists for {n_folds} folds")

    p_stable = np.empty(labels.size)
    estimators, columns = [], []
    for fold in range(n_folds):
        held_out = folds == fold
        fold_columns = list(columns_per_fold[fold])
        fitted = clone(estimator).fit(X.loc[~held_out, fold_columns], labels[~held_out])
        p_stable[held_out] = stable_probability(fitted, X.loc[held_out, fold_columns])
        estimators.append(fitted)
        columns.append(tuple(fold_columns))

    return CrossValidationResult(
        oof=oof_table(X, folds, labels, p_stable),
        estimators=tuple(estimators),
        columns=tuple(columns),
    )
