"""Steps that start with the trunk outside the PSV's trunk range, and how much of each
result rests on them.

The PSV keeps the trunk angle within ``psv.trunk_range`` = [lo, hi] at every collocation
node except the fixed start (``psv/transcription.py``). A step whose initial trunk angle is
outside,

    outside_i  ⇔  S1_Q3_i < lo  or  S1_Q3_i > hi,

is stable only if the trunk comes back inside within the first interval (≥ 12.5 ms). In the
quick sample none did: these steps are unstable (or failed) and recognisable from the
initial condition alone, so a classifier that reads the initial trunk angle scores them for
free. This module re-scores every model's out-of-fold predictions on the steps that start
inside the range,

    ROC AUC_inside = ROC AUC({(y_i, p_i) : lo ≤ S1_Q3_i ≤ hi}),

with the paper's first conclusion (every family beats the initial-condition baseline)
checked again on that subset. No model is retrained: this is the same predictions, scored
on the harder part of the dataset.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import pandas as pd

from step_viability.dataset.schema import ID_COLUMN, LABEL_COLUMN
from step_viability.modeling.metrics import classification_metrics
from step_viability.report import findings

START_TRUNK = "S1_Q3"
OOF_ID = "row_id"


def starts_outside_trunk_range(start_trunk: np.ndarray,
                               trunk_range: tuple[float, float]) -> np.ndarray:
    """``S1_Q3 < lo or S1_Q3 > hi`` per step (the range is closed)."""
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
    n_unstable = int(np.sum(labels == 0))
    n_outside = {"stable": int(np.sum(outside & (labels == 1))),
                 "unstable": int(np.sum(outside & (labels == 0)))}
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
