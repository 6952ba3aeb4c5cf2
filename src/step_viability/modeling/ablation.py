"""Low-dimensional classifiers (paper section 3.3, Table 3): for each importance method a
forest on its top-k features, and the PCA-k reference, all scored by the same stratified
K-fold CV (``cv``), on the same folds as the full-feature forest.

Where the top-k ranking comes from (``ablation.selection``):

- ``nested`` (default, honest): for every outer fold f the four importances are computed by
  :func:`compute_importances` on the rows outside fold f only (its own inner K-fold CV, same
  ``cv`` parameters), and fold f's forest uses that fold's top-k. No label of a held-out row
  influences which features its model sees; different folds may select different features
  (``AblationArm.features``).
- ``full_data`` (the paper's protocol, optimistic): one ranking on all rows — the same ranking
  the importance stage reports — used by every fold. The held-out labels took part in the
  choice (and permutation/SHAP rankings use held-out predictions of all rows), so the CV score
  of the top-k forest is biased upwards; how much depends on how many features compete for
  the k places.

PCA-k: standardise → PCA(k) → forest as one pipeline refitted per training split, so the
reference never sees held-out rows either.

``on_step``, when given, is called with ``"rankings"`` once the rankings are made and then
with each arm's name once it is scored (:func:`n_steps` calls in all), e.g. for a progress
bar.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pandas as pd
from joblib import Parallel, delayed
from sklearn.base import ClassifierMixin

from step_viability.modeling.cross_validation import (
    CrossValidationResult,
    as_labels,
    assign_folds,
    cross_validate,
)
from step_viability.modeling.estimators import make_forest, make_pca_forest
from step_viability.modeling.importance import ImportanceResult, compute_importances, top_features
from step_viability.modeling.metrics import Evaluation, evaluate
from step_viability.modeling.params import METRIC_NAMES, ModelingParams

PCA_ARM = "pca"


@dataclass(frozen=True)
class AblationArm:
    """``features[f]``: the columns fold f's model was given (its top-k, best first; for PCA
    all columns, which it projects to k components)."""

    features: tuple[tuple[str, ...], ...]
    cv: CrossValidationResult
    evaluation: Evaluation


@dataclass(frozen=True)
class AblationResult:
    """``arms``: one per method of ``ablation.methods``, then ``"pca"``.
    ``pca_explained_variance[f]``: fraction of the standardised variance the k components of
    fold f keep (the paper matches this dimension to k)."""

    selection: str
    k: int
    arms: dict[str, AblationArm]
    pca_explained_variance: tuple[float, ...]

    @property
    def metrics(self) -> pd.DataFrame:
        """Table 3 for one family: one row per arm, the 8 metrics as columns."""
        return pd.DataFrame(
            [arm.evaluation.metrics for arm in self.arms.values()],
            index=pd.Index(list(self.arms), name="arm"),
            columns=list(METRIC_NAMES),
        )

    @property
    def selections(self) -> pd.DataFrame:
        """Tidy selected features: columns ``arm``, ``fold``, ``rank``, ``feature``."""
        return pd.DataFrame(
            [
                {"arm": name, "fold": fold, "rank": rank, "feature": feature}
                for name, arm in self.arms.items()
                if name != PCA_ARM
                for fold, features in enumerate(arm.features)
                for rank, feature in enumerate(features, start=1)
            ]
        )


def _rank(
    X: pd.DataFrame, labels: np.ndarray, params: ModelingParams, n_jobs: int,
    groups: np.ndarray | None = None,
) -> ImportanceResult:
    folds = assign_folds(labels, params.cv, groups)
    cv_result = cross_validate(X, labels, make_forest(params.model, n_jobs), folds)
    return compute_importances(X, labels, cv_result, params, n_jobs, params.ablation.methods)


def n_steps(params: ModelingParams) -> int:
    """The calls of ``ablate``'s ``on_step``: the rankings, one per method's arm, PCA-k."""
    return 1 + len(params.ablation.methods) + 1


def ablate(
    X: pd.DataFrame, y: pd.Series | np.ndarray, params: ModelingParams, n_jobs: int = 1,
    groups: np.ndarray | None = None, on_step: Callable[[str], None] | None = None,
) -> AblationResult:
    """Top-k forests per importance method and the PCA-k reference (module docstring);
    ``groups`` (one per row) when ``cv.groups`` is set, for the outer folds and each nested
    ranking's inner folds alike."""
    done = on_step or (lambda _step: None)
    labels = as_labels(y)
    k, selection = params.ablation.k, params.ablation.selection
    if k > X.shape[1]:
        raise ValueError(f"ablation.k = {k} exceeds the {X.shape[1]} feature columns")
    folds = assign_folds(labels, params.cv, groups)
    n_folds = params.cv.n_splits
    if selection == "nested":
        # One single-threaded ranking per worker process: permutation and SHAP run on one core,
        # so spreading the K rankings over n_jobs processes is what keeps every core busy.
        rankings = Parallel(n_jobs=n_jobs)(
            delayed(_rank)(X[folds != f], labels[folds != f], params, 1,
                           None if groups is None else groups[folds != f])
            for f in range(n_folds)
        )
    else:
        rankings = [_rank(X, labels, params, n_jobs, groups)] * n_folds
    done("rankings")

    def scored(arm: str, estimator: ClassifierMixin,
               features: tuple[tuple[str, ...], ...]) -> AblationArm:
        cv_result = cross_validate(X, labels, estimator, folds, features)
        scored_arm = AblationArm(features, cv_result,
                                 evaluate(cv_result.oof, params.metrics.threshold))
        done(arm)
        return scored_arm

    arms = {
        method: scored(
            method, make_forest(params.model, n_jobs),
            tuple(top_features(ranking.table, method, k) for ranking in rankings),
        )
        for method in params.ablation.methods
    }
    arms[PCA_ARM] = scored(PCA_ARM, make_pca_forest(params.model, k, n_jobs),
                           (tuple(X.columns),) * n_folds)
    explained = tuple(
        float(pipeline.named_steps["pca"].explained_variance_ratio_.sum())
        for pipeline in arms[PCA_ARM].cv.estimators
    )
    return AblationResult(selection, k, arms, explained)
