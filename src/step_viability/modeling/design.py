"""The design matrices the classifiers see, one per name (:func:`load_design`):

- a feature family ``<family>``: ``data/features/<family>.parquet`` (``condition_id``,
  ``label``, ``<series>__<feature>`` columns);
- the baseline ``initial``: the ten initial-state values ``S1_Q1`` … ``S1_dQ5`` of
  ``data/steps.parquet``, each its own "series".

**Non-finite values** (the feature stage writes NaN where a feature is undefined, see
docs/features.md): a column holding NaN or ±inf in any row is dropped, for every row, and
listed with its count of non-finite rows in the metrics file and the report. Rows are never
dropped: the balanced table stays balanced and every model of a family sees the same steps.
Imputation was rejected: PCA and the library's finiteness check refuse NaN, a per-fold
imputer would make the fold estimators pipelines (the importance methods need the forests
themselves), and an imputed value is a feature value no step ever had.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd
import pyarrow.parquet as pq

from step_viability.dataset.schema import ID_COLUMN, INITIAL_STATE_COLUMNS, LABEL_COLUMN
from step_viability.features.params import INITIAL
from step_viability.paths import PathTable


@dataclass(frozen=True)
class Design:
    """The classifier's inputs for one name (a family or ``initial``): ``X`` indexed by
    ``condition_id``, ``y`` (1 = stable) aligned with it, and the columns dropped for
    non-finite values (name → number of non-finite rows)."""

    name: str
    X: pd.DataFrame
    y: pd.Series
    dropped: dict[str, int]

    def summary(self) -> dict[str, Any]:
        """Rows, kept features, stable rows and the dropped columns, JSON-ready."""
        return {"n_rows": len(self.X), "n_features": self.X.shape[1],
                "n_stable": int(self.y.sum()), "dropped_columns": dict(self.dropped)}


def finite_design(name: str, table: pd.DataFrame) -> Design:
    """Split ``table`` (``condition_id``, ``label``, feature columns) into a :class:`Design`,
    dropping every column that is non-finite in any row (module docstring); rows sorted by
    ``condition_id``."""
    table = table.sort_values(ID_COLUMN, kind="stable").set_index(ID_COLUMN)
    features = table.drop(columns=LABEL_COLUMN).astype(float)
    non_finite = (~np.isfinite(features.to_numpy())).sum(axis=0)
    dropped = {c: int(n) for c, n in zip(features.columns, non_finite, strict=True) if n}
    if len(dropped) == features.shape[1]:
        raise ValueError(f"{name}: every feature column has non-finite values: {dropped}")
    return Design(name, features.drop(columns=list(dropped)),
                  table[LABEL_COLUMN].astype(int), dropped)


def load_design(layout: PathTable, name: str) -> Design:
    """The design matrix of a family, or of ``initial`` (module docstring)."""
    if name == INITIAL:
        columns = [ID_COLUMN, LABEL_COLUMN, *INITIAL_STATE_COLUMNS]
        table = pq.read_table(layout.steps, columns=columns).to_pandas()
    else:
        table = pq.read_table(layout.features(name)).to_pandas()
    return finite_design(name, table)
