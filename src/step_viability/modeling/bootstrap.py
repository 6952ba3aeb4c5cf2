"""Bootstrap 95% intervals of a classifier's metrics on one set of scored steps.

**Stratified percentile bootstrap.** With n₁ stable and n₀ unstable rows, replicate b draws
n₁ stable rows and n₀ unstable rows with replacement (rows keep their label and score), so
every replicate has both classes in the sample's proportion and its ROC AUC is defined. A
replicate is a vector of multiplicities w_i (a multinomial draw per class); its metrics are
the weighted counts

    TP = Σ_{y_i=1} w_i·[p_i > t],   TN = Σ_{y_i=0} w_i·[p_i ≤ t],
    recall = TP / n₁,   specificity = TN / n₀,   balanced accuracy = (recall + specificity)/2,

    ROC AUC = (1/(n₁ n₀)) Σ_{y_i=1} Σ_{y_j=0} w_i w_j ([p_i > p_j] + ½[p_i = p_j])

(the Mann–Whitney form: ties count half, as in the trapezoidal ROC AUC of
``modeling.metrics``). The interval is [q_{α/2}, q_{1−α/2}] of the B replicate values (numpy's
linear quantiles), α = 0.05; the point value is the metric of the sample itself
(``classification_metrics``), which need not be the replicates' median.

A seeded ``numpy.random.Generator`` draws the multiplicities, so equal inputs, ``n_boot``
and ``seed`` give equal intervals.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from step_viability.modeling.metrics import classification_metrics

INTERVAL_METRICS = ("roc_auc", "balanced_accuracy", "specificity", "recall")
CHUNK = 256  # replicates evaluated at once (memory: CHUNK × distinct scores floats)


def _class_multiplicities(rng: np.random.Generator, n: int, size: int) -> np.ndarray:
    """``size`` multinomial draws of ``n`` rows out of ``n``, equally likely: (size, n)."""
    if n == 0:
        return np.zeros((size, 0), dtype=np.int64)
    return rng.multinomial(n, np.full(n, 1.0 / n), size=size)


def replicate_metrics(y_true: np.ndarray, p_stable: np.ndarray, threshold: float,
                      n_boot: int, seed: int) -> dict[str, np.ndarray]:
    """The ``INTERVAL_METRICS`` of ``n_boot`` stratified bootstrap replicates (module
    docstring), each an array of length ``n_boot``."""
    y = np.asarray(y_true).astype(int)
    p = np.asarray(p_stable, dtype=float)
    positive, negative = np.flatnonzero(y == 1), np.flatnonzero(y == 0)
    n1, n0 = positive.size, negative.size
    if n1 == 0 or n0 == 0:
        raise ValueError(f"the bootstrap needs both classes (stable {n1}, unstable {n0})")
    rng = np.random.default_rng(seed)
    levels, level_of = np.unique(p, return_inverse=True)
    pos_level, neg_level = level_of[positive], level_of[negative]
    pos_predicted = p[positive] > threshold
    neg_predicted = p[negative] > threshold
    out = {name: np.empty(n_boot) for name in INTERVAL_METRICS}
    for start in range(0, n_boot, CHUNK):
        size = min(CHUNK, n_boot - start)
        w1 = _class_multiplicities(rng, n1, size)               # (size, n1)
        w0 = _class_multiplicities(rng, n0, size)               # (size, n0)
        recall = (w1 * pos_predicted).sum(axis=1) / n1
        specificity = (w0 * ~neg_predicted).sum(axis=1) / n0
        # weights of the unstable rows per distinct score, and those strictly below each
        neg_at = np.zeros((size, levels.size))
        np.add.at(neg_at, (slice(None), neg_level), w0)
        neg_below = np.cumsum(neg_at, axis=1) - neg_at
        pairs = neg_below[:, pos_level] + 0.5 * neg_at[:, pos_level]   # (size, n1)
        auc = (w1 * pairs).sum(axis=1) / (n1 * n0)
        block = slice(start, start + size)
        out["roc_auc"][block] = auc
        out["recall"][block] = recall
        out["specificity"][block] = specificity
        out["balanced_accuracy"][block] = (recall + specificity) / 2
    return out


def metrics_with_intervals(y_true: np.ndarray, p_stable: np.ndarray, threshold: float,
                           n_boot: int, seed: int, level: float = 0.95,
                           names: Sequence[str] = INTERVAL_METRICS) -> dict[str, Any]:
    """The 8 metrics of the sample at ``threshold`` and, for ``names``, their stratified
    bootstrap ``level`` interval (module docstring) as ``<name>_ci95``; with the counts
    ``n``, ``n_stable``, ``n_unstable`` and the ``threshold``."""
    y = np.asarray(y_true).astype(int)
    metrics: dict[str, Any] = classification_metrics(y, p_stable, threshold)
    replicates = replicate_metrics(y, p_stable, threshold, n_boot, seed)
    alpha = 1.0 - level
    for name in names:
        low, high = np.quantile(replicates[name], [alpha / 2, 1 - alpha / 2])
        metrics[f"{name}_ci95"] = [float(low), float(high)]
    return {**metrics, "threshold": float(threshold), "n": int(y.size),
            "n_stable": int(np.sum(y == 1)), "n_unstable": int(np.sum(y == 0))}


def balanced_resample(y_true: np.ndarray, seed: int) -> np.ndarray:
    """Row indices (sorted) of a class-balanced subsample: every row of the smaller class
    and as many rows of the larger one, drawn without replacement (seeded)."""
    y = np.asarray(y_true).astype(int)
    positive, negative = np.flatnonzero(y == 1), np.flatnonzero(y == 0)
    n = min(positive.size, negative.size)
    rng = np.random.default_rng(seed)
    keep = [rows if rows.size == n else rng.choice(rows, size=n, replace=False)
            for rows in (positive, negative)]
    return np.sort(np.concatenate(keep))
