"""A fitted random forest as flat node arrays, evaluated by one compiled loop.

For a forest of T trees, scikit-learn's probability of the stable class is

    p(x) = (1/T) Σ_t v_t(leaf_t(x)),   v_t(ℓ) = w_t(ℓ, stable) / Σ_c w_t(ℓ, c)

where ``leaf_t(x)`` follows ``x[feature] <= threshold`` to the left child from the root, and the
comparison is made on ``x`` cast to float32 (scikit-learn's trees store float64 thresholds
but compare float32 inputs). :func:`predict_stable` does the same, on every tree's nodes laid
end to end (``roots[t]`` is the first node of tree t; children are absolute indices), without
a Python call per tree or per sample.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
import numpy.typing as npt
from sklearn.ensemble import RandomForestClassifier

LEAF = -1


@dataclass(frozen=True, eq=False)
class FlatForest:
    """Every node of every tree: ``feature`` (``LEAF`` at leaves), ``threshold``, ``left``,
    ``right`` (absolute node indices) and ``value`` (the leaf's stable fraction ``v``; 0 at
    internal nodes); ``roots[t]`` is tree t's root. ``n_features`` columns in ``x``."""

    feature: npt.NDArray[np.int32]
    threshold: npt.NDArray[np.float64]
    left: npt.NDArray[np.int32]
    right: npt.NDArray[np.int32]
    value: npt.NDArray[np.float64]
    roots: npt.NDArray[np.int32]
    n_features: int

    @property
    def n_trees(self) -> int:
        return int(self.roots.size)

    @property
    def n_nodes(self) -> int:
        return int(self.feature.size)

    @property
    def nbytes(self) -> int:
        """Memory of the node arrays [bytes]."""
        return sum(a.nbytes for a in (self.feature, self.threshold, self.left, self.right,
                                      self.value, self.roots))


def flatten_forest(forest: RandomForestClassifier, positive_class: int = 1) -> FlatForest:
    """The node arrays of a fitted binary forest, ``value`` the fraction of ``positive_class``."""
    classes = list(forest.classes_)
    if positive_class not in classes or len(classes) != 2:
        raise ValueError(f"expected a binary forest with class {positive_class}, got {classes}")
    column = classes.index(positive_class)
    parts: dict[str, list[np.ndarray]] = {k: [] for k in ("feature", "threshold", "left",
                                                          "right", "value")}
    roots, offset = [], 0
    for estimator in forest.estimators_:
        tree = estimator.tree_
        is_leaf = tree.children_left < 0
        weights = tree.value[:, 0, :]
        parts["feature"].append(np.where(is_leaf, LEAF, tree.feature))
        parts["threshold"].append(np.where(is_leaf, 0.0, tree.threshold))
        parts["left"].append(np.where(is_leaf, LEAF, tree.children_left + offset))
        parts["right"].append(np.where(is_leaf, LEAF, tree.children_right + offset))
        parts["value"].append(np.where(is_leaf, weights[:, column] / weights.sum(axis=1), 0.0))
        roots.append(offset)
        offset += tree.node_count
    dtypes = {"feature": np.int32, "threshold": np.float64, "left": np.int32,
              "right": np.int32, "value": np.float64}
    arrays = {k: np.ascontiguousarray(np.concatenate(v), dtype=dtypes[k])
              for k, v in parts.items()}
    return FlatForest(**arrays, roots=np.array(roots, dtype=np.int32),
                      n_features=int(forest.n_features_in_))


@numba.njit(cache=True, nogil=True)
def _predict(feature: npt.NDArray[np.int32], threshold: npt.NDArray[np.float64],
             left: npt.NDArray[np.int32], right: npt.NDArray[np.int32],
             value: npt.NDArray[np.float64], roots: npt.NDArray[np.int32],
             x: npt.NDArray[np.float32]) -> npt.NDArray[np.float64]:
    out = np.empty(x.shape[0])
    for row in range(x.shape[0]):
        total = 0.0
        for root in roots:
            node = root
            while feature[node] >= 0:
                node = left[node] if x[row, feature[node]] <= threshold[node] else right[node]
            total += value[node]
        out[row] = total / roots.size
    return out


def predict_stable(forest: FlatForest, X: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """``p(x)`` of the module docstring for every row of ``X`` (``(n, n_features)``)."""
    x = np.ascontiguousarray(X, dtype=np.float32)
    if x.ndim != 2 or x.shape[1] != forest.n_features:
        raise ValueError(f"expected (n, {forest.n_features}) features, got {x.shape}")
    return _predict(forest.feature, forest.threshold, forest.left, forest.right, forest.value,
                    forest.roots, x)
