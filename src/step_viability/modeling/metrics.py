"""The paper's Table 2 metrics on out-of-fold predictions, per fold, and the ROC curve.

Stable = 1 is the positive class. At threshold t a step is predicted stable iff
``p_stable > t`` (strict: at t = 0.5 this is exactly ``RandomForestClassifier.predict``, whose
ties go to the first class, unstable; it is also the cautious side, a false "stable" being
the costly error). With TP, FP, TN, FN the confusion counts at t:

    precision          = TP / (TP + FP)
    recall             = TP / (TP + FN)                  (sensitivity, true-positive rate)
    specificity        = TN / (TN + FP)                  (true-negative rate)
    npv                = TN / (TN + FN)                  (negative predictive value)
    f1                 = 2 TP / (2 TP + FP + FN)         (harmonic mean of precision, recall)
    balanced_accuracy  = (recall + specificity) / 2

Zero-division rule: a ratio whose denominator is 0 (e.g. precision when nothing is predicted
stable, npv when nothing is predicted unstable) is defined as 0.0, silently — the same value
as scikit-learn's ``zero_division=0``.

The two ranking metrics do not use t. Sorting the scores decreasingly and cutting after each
distinct value s_i (rows with ``p_stable >= s_i`` predicted stable) gives cumulative counts
TP_i, FP_i; with P = TP + FN and N = TN + FP:

    roc_auc            = Σ_i (FPR_i − FPR_{i−1}) (TPR_i + TPR_{i−1}) / 2,
                         FPR_i = FP_i / N, TPR_i = TP_i / P, from (0, 0)
                         (trapezoids: tied scores count one half, as Mann–Whitney's U)
    average_precision  = Σ_i (R_i − R_{i−1}) · P_i,  R_i = TP_i / P, P_i = TP_i / (TP_i + FP_i),
                         R_0 = 0 (step-wise, no interpolation: scikit-learn's definition)

Both are NaN when the labels hold a single class (they are undefined there).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from step_viability.modeling.params import METRIC_NAMES


@dataclass(frozen=True)
class Evaluation:
    """``metrics``: the 8 metrics on the pooled OOF predictions (the headline numbers);
    ``fold_metrics``: one row per fold (column ``fold`` then the 8 metrics);
    ``roc``: ROC points of the pooled OOF predictions (columns ``fpr``, ``tpr``,
    ``threshold``), ready for a DVC plot."""

    metrics: dict[str, float]
    fold_metrics: pd.DataFrame
    roc: pd.DataFrame


def _ratio(numerator: float, denominator: float) -> float:
    return float(numerator / denominator) if denominator > 0 else 0.0


def _ranked_counts(y_true: np.ndarray, scores: np.ndarray) -> tuple[np.ndarray, ...]:
    """Distinct scores in decreasing order and the cumulative TP, FP when every row scoring at
    least that much is predicted positive."""
    order = np.argsort(-scores, kind="mergesort")
    sorted_scores, sorted_labels = scores[order], y_true[order]
    last_of_each_value = np.r_[np.flatnonzero(np.diff(sorted_scores)), sorted_scores.size - 1]
    true_positives = np.cumsum(sorted_labels)[last_of_each_value]
    false_positives = last_of_each_value + 1 - true_positives
    return sorted_scores[last_of_each_value], true_positives, false_positives


def _roc_auc(true_positives: np.ndarray, false_positives: np.ndarray) -> float:
    tpr = np.r_[0, true_positives] / true_positives[-1]
    fpr = np.r_[0, false_positives] / false_positives[-1]
    return float(np.sum(np.diff(fpr) * (tpr[1:] + tpr[:-1]) / 2))


def _average_precision(true_positives: np.ndarray, false_positives: np.ndarray) -> float:
    recall_gain = np.diff(np.r_[0, true_positives]) / true_positives[-1]
    precision = true_positives / (true_positives + false_positives)
    return float(np.sum(recall_gain * precision))


def classification_metrics(
    y_true: np.ndarray, p_stable: np.ndarray, threshold: float = 0.5
) -> dict[str, float]:
    """The 8 metrics of the module docstring, keyed by :data:`METRIC_NAMES`."""
    y_true = np.asarray(y_true).astype(int)
    p_stable = np.asarray(p_stable, dtype=float)
    predicted_stable = p_stable > threshold
    tp = int(np.sum(predicted_stable & (y_true == 1)))
    fp = int(np.sum(predicted_stable & (y_true == 0)))
    tn = int(np.sum(~predicted_stable & (y_true == 0)))
    fn = int(np.sum(~predicted_stable & (y_true == 1)))
    recall, specificity = _ratio(tp, tp + fn), _ratio(tn, tn + fp)

    both_classes = 0 < tp + fn < y_true.size
    if both_classes:
        _, true_positives, false_positives = _ranked_counts(y_true, p_stable)
        roc_auc = _roc_auc(true_positives, false_positives)
        average_precision = _average_precision(true_positives, false_positives)
    else:
        roc_auc = average_precision = float("nan")

    return {
        "balanced_accuracy": (recall + specificity) / 2,
        "precision": _ratio(tp, tp + fp),
        "recall": recall,
        "f1": _ratio(2 * tp, 2 * tp + fp + fn),
        "specificity": specificity,
        "npv": _ratio(tn, tn + fn),
        "roc_auc": roc_auc,
        "average_precision": average_precision,
    }


def roc_points(y_true: np.ndarray, p_stable: np.ndarray) -> pd.DataFrame:
    """ROC curve: at row i, rows with ``p_stable >= threshold_i`` are predicted stable.

    The first point (0, 0) gets the smallest float above the highest score as its threshold
    (nothing predicted stable; finite, so the table serialises to JSON). Points collinear with
    their neighbours are dropped, as in ``sklearn.metrics.roc_curve(drop_intermediate=True)``;
    the area under the points is unchanged.
    """
    y_true = np.asarray(y_true).astype(int)
    p_stable = np.asarray(p_stable, dtype=float)
    if not 0 < y_true.sum() < y_true.size:
        raise ValueError("an ROC curve needs both stable and unstable rows")
    thresholds, true_positives, false_positives = _ranked_counts(y_true, p_stable)
    corner = np.ones(thresholds.size, dtype=bool)
    corner[1:-1] = (np.diff(false_positives, 2) != 0) | (np.diff(true_positives, 2) != 0)
    thresholds = thresholds[corner]
    return pd.DataFrame(
        {
            "fpr": np.r_[0, false_positives[corner]] / false_positives[-1],
            "tpr": np.r_[0, true_positives[corner]] / true_positives[-1],
            "threshold": np.r_[np.nextafter(thresholds[0], np.inf), thresholds],
        }
    )


def _oof_metrics(oof: pd.DataFrame, threshold: float) -> dict[str, float]:
    return classification_metrics(oof["y_true"].to_numpy(), oof["p_stable"].to_numpy(), threshold)


def evaluate(oof: pd.DataFrame, threshold: float = 0.5) -> Evaluation:
    """Pooled and per-fold metrics and the pooled ROC curve of an OOF table
    (columns ``fold``, ``y_true``, ``p_stable``)."""
    fold_metrics = pd.DataFrame(
        [
            {"fold": int(fold), **_oof_metrics(rows, threshold)}
            for fold, rows in oof.groupby("fold", sort=True)
        ]
    )
    return Evaluation(
        metrics=_oof_metrics(oof, threshold),
        fold_metrics=fold_metrics,
        roc=roc_points(oof["y_true"].to_numpy(), oof["p_stable"].to_numpy()),
    )


def evaluation_record(evaluation: Evaluation) -> dict[str, Any]:
    """``{"metrics": {8 metrics}, "folds": {"fold_0": {8 metrics}, ...}}`` for a metrics
    file (DVC reads the nested numbers)."""
    folds = {
        f"fold_{int(row['fold'])}": {name: float(row[name]) for name in METRIC_NAMES}
        for _, row in evaluation.fold_metrics.iterrows()
    }
    return {"metrics": {name: float(evaluation.metrics[name]) for name in METRIC_NAMES},
            "folds": folds}
