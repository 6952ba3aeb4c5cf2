"""The classifiers off the grid: the held-out steps as design matrices, and a model's
held-out figures beside its out-of-fold ones (docs/holdout.md).

The held-out set (``data/holdout.parquet``, ``dataset.holdout``) holds continuous initial
states between the grid points with their PSV labels and planned steps, keyed by
``holdout_id``. :class:`HeldOutSet` reads its decided rows; :func:`family_matrix` and
:func:`initial_matrix` give the inputs a family's forest and the initial-state baseline
read, computed exactly as for the balanced steps (``features.extract`` on the same series).

:func:`compare_scores` scores one model three ways, each with stratified bootstrap 95%
intervals (``modeling.bootstrap``) of ROC AUC, balanced accuracy, specificity and recall
at a threshold t (a step is predicted stable iff p_stable > t; the holdout_score stage
scores every model at the champion's operating point):

- ``oof``: its out-of-fold predictions on the balanced grid steps (what the report has
  given so far);
- ``holdout``: the held-out steps as labelled (the pool's class mix);
- ``holdout_balanced``: a seeded class-balanced resample of them
  (``bootstrap.balanced_resample``), the mix of the balanced training steps;

and the gap Δ = ROC AUC(held-out) − ROC AUC(out-of-fold). A held-out set with one class
only (a handful of states, say) has no ROC AUC and no interval: its two held-out entries
and Δ are ``None``.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow.parquet as pq

from step_viability.dataset.schema import INITIAL_STATE_COLUMNS, LABEL_COLUMN
from step_viability.features.extract import ExtractionPlan, RaggedSeries, extract_ragged
from step_viability.modeling.bootstrap import balanced_resample, metrics_with_intervals

HOLDOUT_ID = "holdout_id"  # dataset.holdout.HOLDOUT_ID (that module needs the solver)
CAUSE_COLUMN = "cause"


@dataclass(frozen=True, eq=False)
class HeldOutSet:
    """The decided held-out steps: ``ids`` (``holdout_id``), ``y`` (1 = stable), the
    unstable ``causes`` (None when the labels carry none), the S1 ``states`` (n, 10) and the
    planned ``series`` (name → samples per step)."""

    ids: np.ndarray
    y: np.ndarray
    causes: list[str | None] | None
    states: np.ndarray
    series: dict[str, list[np.ndarray]]

    @classmethod
    def read(cls, path: Path, series: tuple[str, ...]) -> HeldOutSet:
        """The rows of ``path`` with a label (failed rows left out), in ``holdout_id``
        order."""
        names = pq.read_schema(path).names
        if HOLDOUT_ID not in names or "condition_id" in names:
            raise ValueError(f"{path} is not a held-out table: it must be keyed by "
                             f"{HOLDOUT_ID}, not condition_id")
        columns = [HOLDOUT_ID, LABEL_COLUMN, *INITIAL_STATE_COLUMNS, *series]
        if CAUSE_COLUMN in names:
            columns.append(CAUSE_COLUMN)
        table = pq.read_table(path, columns=columns).sort_by(HOLDOUT_ID)
        table = table.filter(table[LABEL_COLUMN].is_valid())
        return cls(
            ids=table[HOLDOUT_ID].to_numpy(),
            y=table[LABEL_COLUMN].to_numpy().astype(int),
            causes=table[CAUSE_COLUMN].to_pylist() if CAUSE_COLUMN in names else None,
            states=np.column_stack([table[c].to_numpy() for c in INITIAL_STATE_COLUMNS])
            if len(table) else np.zeros((0, len(INITIAL_STATE_COLUMNS))),
            series={s: [np.asarray(v, dtype=np.float64) for v in table[s].to_pylist()]
                    for s in series},
        )

    def __len__(self) -> int:
        return len(self.ids)

    def step(self, i: int) -> dict[str, np.ndarray]:
        """Step ``i`` as the served model takes it: ``{series: samples}``."""
        return {name: values[i] for name, values in self.series.items()}

    def unstable_causes(self) -> dict[str, int] | None:
        """How many unstable steps have each cause (``"none"``: a row without one), by
        cause; ``None`` when the labels carry no causes."""
        if self.causes is None:
            return None
        return dict(sorted(Counter(c or "none" for c, label in zip(self.causes, self.y,
                                                                   strict=True)
                                   if label == 0).items()))

    def subset(self, rows: np.ndarray) -> HeldOutSet:
        """The rows ``rows`` (indices or a mask) of this set."""
        rows = np.flatnonzero(rows) if np.asarray(rows).dtype == bool else np.asarray(rows)
        return HeldOutSet(self.ids[rows], self.y[rows],
                          None if self.causes is None else [self.causes[i] for i in rows],
                          self.states[rows],
                          {s: [v[i] for i in rows] for s, v in self.series.items()})


def family_matrix(plan: ExtractionPlan, held_out: HeldOutSet) -> pd.DataFrame:
    """The features of ``plan`` (a family's, all its columns) of every held-out step,
    indexed by ``holdout_id``; NaN where a feature is undefined for a step."""
    ragged = {s: RaggedSeries.from_arrays(held_out.series[s]) for s in plan.series}
    values = extract_ragged(plan, ragged) if len(held_out) else np.zeros((0, len(plan.columns)))
    return pd.DataFrame(values, index=pd.Index(held_out.ids, name=HOLDOUT_ID),
                        columns=list(plan.columns))


def initial_matrix(held_out: HeldOutSet) -> pd.DataFrame:
    """The ten initial-state values the baseline reads, indexed by ``holdout_id``."""
    return pd.DataFrame(held_out.states, index=pd.Index(held_out.ids, name=HOLDOUT_ID),
                        columns=list(INITIAL_STATE_COLUMNS))


def compare_scores(oof: pd.DataFrame, y_holdout: np.ndarray, p_holdout: np.ndarray,
                   threshold: float, n_boot: int, seed: int) -> dict[str, Any]:
    """One model's ``oof`` (``y_true``, ``p_stable``), held-out and class-balanced held-out
    figures at ``threshold``, each with bootstrap intervals (module docstring), and
    ``delta_roc_auc`` = held-out − out-of-fold."""
    y_holdout = np.asarray(y_holdout).astype(int)
    p_holdout = np.asarray(p_holdout, dtype=float)
    out: dict[str, Any] = {
        "oof": metrics_with_intervals(oof["y_true"].to_numpy(), oof["p_stable"].to_numpy(),
                                      threshold, n_boot, seed),
        "holdout": None, "holdout_balanced": None, "delta_roc_auc": None,
    }
    if not has_both_classes(y_holdout):
        return out
    balanced = balanced_resample(y_holdout, seed)
    out["holdout"] = metrics_with_intervals(y_holdout, p_holdout, threshold, n_boot, seed)
    out["holdout_balanced"] = metrics_with_intervals(y_holdout[balanced], p_holdout[balanced],
                                                     threshold, n_boot, seed)
    out["delta_roc_auc"] = out["holdout"]["roc_auc"] - out["oof"]["roc_auc"]
    return out


def has_both_classes(y: np.ndarray) -> bool:
    """Whether the labels ``y`` (1 = stable) hold at least one row of each class."""
    y = np.asarray(y).astype(int)
    return bool(np.any(y == 1) and np.any(y == 0))
