"""Two shortcuts to the label that need no learned feature, and how much of each result
rests on them.

**Steps that start with the trunk outside the PSV's trunk range.** The PSV keeps the trunk
angle within ``psv.trunk_range`` = [lo, hi] at every collocation node except the fixed start
(``psv/transcription.py``). A step whose initial trunk angle is outside,

    outside_i  ⇔  S1_Q3_i < lo  or  S1_Q3_i > hi,

is stable only if the trunk comes back inside within the first interval (≥ 12.5 ms); in the
paper profile's sample none did. A classifier that reads the initial trunk angle scores
these steps for free, so :func:`trunk_start_summary` re-scores every model's out-of-fold
predictions on the steps that start inside the range,

    ROC AUC_inside = ROC AUC({(y_i, p_i) : lo ≤ S1_Q3_i ≤ hi}),

and checks the paper's first conclusion (every family beats the initial-condition baseline)
again on them. No model is retrained: the same predictions, scored on the harder part.

**Plans that show the violated bound.** An unstable label's planned step is the plan with
the least fall slack (docs/psv.md): its series may cross the posture bounds that the slack
relaxes. :func:`plan_exceedance` measures by how much a plan's 1 kHz series cross the
trunk and CoM-height bounds,

    e_i = max( max_t Q3_i(t) − hi,  lo − min_t Q3_i(t),  h_min − min_t CoM_y_i(t) )
          (rad or m; e_i ≤ 0: the series stay inside),

and :func:`plan_exceedance_summary` scores −e_i as a classifier that was never trained:
ROC AUC(y, −e) says how far the label can be read off the planned series' extremes alone.
A stable plan meets the bounds at its collocation nodes only, so its sampled series may
cross them slightly between nodes. Beside it, the series length (the step time T₁, as many
samples as milliseconds) is scored the same way, oriented: max(A, 1 − A) with
A = ROC AUC(y, T₁).

**The benchmark's test.** :func:`leak_scores` sets every model beside the three scores that
need no learned feature (the crossing score −e, the length-only score and the
initial-state baseline) with the gaps, and checks the rule that the planned series do not
give the label away: ROC AUC(y, −e) ≤ :data:`MAX_CROSSING_ROC_AUC`.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import pandas as pd

from step_viability.dataset.schema import ID_COLUMN, LABEL_COLUMN
from step_viability.dataset.selection import STABLE, UNSTABLE
from step_viability.modeling.cross_validation import OOF_COLUMNS
from step_viability.modeling.metrics import classification_metrics
from step_viability.report import findings

START_TRUNK = "S1_Q3"
OOF_ID = OOF_COLUMNS[0]  # the step's condition id
PLAN_SERIES = ("Q3", "CoM_y")
EXCEEDANCE_QUANTILES = (0.1, 0.5, 0.9)
MAX_CROSSING_ROC_AUC = 0.90  # the crossing score's ROC AUC above this: the series show the label


def starts_outside_trunk_range(start_trunk: np.ndarray,
                               trunk_range: tuple[float, float]) -> np.ndarray:
    """``S1_Q3 < lo or S1_Q3 > hi`` per step (the range is closed): the rule of
    ``psv.params.outside_trunk_range``, which this layer may not import (a test keeps the
    two equal)."""
    start_trunk = np.asarray(start_trunk, dtype=float)
    lo, hi = trunk_range
    return (start_trunk < lo) | (start_trunk > hi)


def trunk_start_summary(steps: pd.DataFrame, oof: Mapping[str, pd.DataFrame],
                        trunk_range: tuple[float, float], baseline: str) -> dict[str, Any]:
    """Counts of the steps (``condition_id``, ``S1_Q3``, ``label``) starting outside
    ``trunk_range`` per class, and per model (name → OOF table ``row_id``, ``y_true``,
    ``p_stable``) its ROC AUC on all steps and on those starting inside; the families
    against ``baseline`` on the inside steps (:func:`findings.families_vs_baseline`)."""
    outside = starts_outside_trunk_range(steps[START_TRUNK].to_numpy(), trunk_range)
    labels = steps[LABEL_COLUMN].to_numpy()
    inside_ids = set(steps.loc[~outside, ID_COLUMN].tolist())
    n_unstable = int(np.sum(labels == UNSTABLE))
    n_outside = {"stable": int(np.sum(outside & (labels == STABLE))),
                 "unstable": int(np.sum(outside & (labels == UNSTABLE)))}
    metrics_inside, roc_auc = {}, {}
    for name, table in oof.items():
        if set(table[OOF_ID]) != set(steps[ID_COLUMN]):
            raise ValueError(f"the out-of-fold predictions of {name!r} are not of the steps")
        inside = table[table[OOF_ID].isin(inside_ids)]
        metrics_inside[name] = classification_metrics(inside["y_true"].to_numpy(),
                                                      inside["p_stable"].to_numpy())
        every = classification_metrics(table["y_true"].to_numpy(), table["p_stable"].to_numpy())
        roc_auc[name] = {"all": every["roc_auc"], "inside": metrics_inside[name]["roc_auc"]}
    return {
        "trunk_range": [float(trunk_range[0]), float(trunk_range[1])],
        "n_steps": len(steps),
        "n_inside": len(inside_ids),
        "n_outside": n_outside,
        "outside_share_of_unstable": n_outside["unstable"] / n_unstable if n_unstable else None,
        "roc_auc": roc_auc,
        "families_vs_baseline_inside": findings.families_vs_baseline(metrics_inside, baseline),
    }


def plan_exceedance(Q3: np.ndarray, CoM_y: np.ndarray, trunk_range: tuple[float, float],
                    min_com_height: float) -> float:
    """e = max(max Q3 − hi, lo − min Q3, h_min − min CoM_y) of one planned step's series
    (the module docstring); ≤ 0 when both series stay within their bounds."""
    lo, hi = trunk_range
    Q3, CoM_y = np.asarray(Q3, dtype=float), np.asarray(CoM_y, dtype=float)
    return float(max(Q3.max() - hi, lo - Q3.min(), min_com_height - CoM_y.min()))


def plan_exceedance_summary(steps: pd.DataFrame, trunk_range: tuple[float, float],
                            min_com_height: float) -> dict[str, Any]:
    """For the steps (``condition_id``, ``label``, ``S1_Q3`` and the series ``Q3``,
    ``CoM_y``): the ROC AUC of −e on all steps and on those that start inside
    ``trunk_range``, the oriented ROC AUC of the series length, and per class the share of
    plans with e > 0 and quantiles of e."""
    e = np.array([plan_exceedance(q, c, trunk_range, min_com_height)
                  for q, c in zip(steps["Q3"], steps["CoM_y"], strict=True)])
    y = steps[LABEL_COLUMN].to_numpy().astype(int)
    inside = ~starts_outside_trunk_range(steps[START_TRUNK].to_numpy(), trunk_range)

    def roc_auc(rows: np.ndarray) -> float:  # rank-based: −e is a score, not a probability
        return classification_metrics(y[rows], -e[rows])["roc_auc"]

    length = classification_metrics(y, np.array([len(q) for q in steps["Q3"]], dtype=float))
    return {
        "min_com_height": float(min_com_height),
        "roc_auc": {"all": roc_auc(np.ones(len(y), dtype=bool)), "inside": roc_auc(inside)},
        "length_roc_auc": max(length["roc_auc"], 1.0 - length["roc_auc"]),
        "per_class": {
            name: {"n": int(np.sum(y == label)),
                   "share_crossing": float(np.mean(e[y == label] > 0)),
                   "quantiles": dict(zip((f"q{round(100 * q):02d}" for q in
                                          EXCEEDANCE_QUANTILES),
                                         np.quantile(e[y == label],
                                                     EXCEEDANCE_QUANTILES).tolist(),
                                         strict=True))}
            for name, label in (("stable", STABLE), ("unstable", UNSTABLE)) if np.any(y == label)},
    }


def leak_scores(exceedance: Mapping[str, Any], roc_auc: Mapping[str, float], baseline: str,
                n_outside_domain: int | None) -> dict[str, Any]:
    """The scores that need no learned feature (``exceedance`` of
    :func:`plan_exceedance_summary`, the ``baseline`` model's ROC AUC) beside every model of
    ``roc_auc`` (name → out-of-fold ROC AUC) with its gaps to each, the number of balanced
    steps outside the PSV's domain at t = 0 (``balance.json``; None if not recorded), and
    whether the crossing score stays at or below :data:`MAX_CROSSING_ROC_AUC`."""
    untrained = {"crossing": exceedance["roc_auc"]["all"],
                 "length": exceedance["length_roc_auc"], "initial_state": roc_auc[baseline]}
    return {
        "n_balanced_outside_domain": n_outside_domain,
        "scores": untrained,
        "max_crossing_roc_auc": MAX_CROSSING_ROC_AUC,
        "crossing_within_rule": bool(untrained["crossing"] <= MAX_CROSSING_ROC_AUC),
        "models": {name: {"roc_auc": auc,
                          **{f"gap_vs_{score}": auc - value for score, value in untrained.items()}}
                   for name, auc in roc_auc.items() if name != baseline},
    }
