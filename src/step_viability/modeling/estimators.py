"""Unfitted scikit-learn estimators built from the ``model:`` parameters.

Cross-validation clones them once per fold, so one template serves every fold. Making a
forest guards scikit-learn's warning filters against its own threads first
(:mod:`~step_viability.modeling.sklearn_threads`).
"""

from __future__ import annotations

from sklearn.decomposition import PCA
from sklearn.ensemble import ExtraTreesClassifier, RandomForestClassifier
from sklearn.pipeline import Pipeline
from sklearn.preprocessing import StandardScaler

from step_viability.modeling.params import ForestParams
from step_viability.modeling.sklearn_threads import guard_warning_filters


def make_forest(model: ForestParams, n_jobs: int = 1) -> RandomForestClassifier:
    """The paper's classifier: a bootstrap random forest (``n_jobs`` threads over trees)."""
    guard_warning_filters()
    return RandomForestClassifier(**model.model_dump(), n_jobs=n_jobs)


def make_extra_trees(model: ForestParams, n_jobs: int = 1) -> ExtraTreesClassifier:
    """Extra Trees (Geurts et al. 2006) with the forest's hyper-parameters, for the second MDI
    ranking: random cut points, and scikit-learn's default of no bootstrap (each tree sees
    every training row)."""
    guard_warning_filters()
    return ExtraTreesClassifier(**model.model_dump(), n_jobs=n_jobs)


def make_pca_forest(model: ForestParams, n_components: int, n_jobs: int = 1) -> Pipeline:
    """Standardise → PCA(``n_components``) → forest, fitted as one pipeline so the scaler and
    the principal axes are learnt on the training folds only (no leakage into held-out rows).
    ``svd_solver="full"`` is deterministic, so PCA needs no seed."""
    return Pipeline(
        [
            ("standardise", StandardScaler()),
            ("pca", PCA(n_components=n_components, svd_solver="full")),
            ("forest", make_forest(model, n_jobs)),
        ]
    )
