"""The balanced step table ``data/steps.parquet``: one row per selected step
(``dataset.schema.STEPS_SCHEMA``, docs/dataset.md), read by the featurize stage."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from step_viability.dataset.filters import outside_domain
from step_viability.dataset.label_run import PAPER_STABLE_FRACTION
from step_viability.dataset.schema import CAPTURE_RATIO_COLUMN, INITIAL_STATE_COLUMNS, STEPS_SCHEMA
from step_viability.dataset.selection import (
    BalancedSelection,
    CoverageGrid,
    balanced_selection,
    coverage_report,
)
from step_viability.psv.params import PSVParams
from step_viability.robot.model import RobotModel
from step_viability.workspace import row_groups, write_batches

PAPER_N_PER_CLASS = 4000
SELECTION_COLUMNS = ("condition_id", "status", "label", "cause", *INITIAL_STATE_COLUMNS)


def select_steps(labels_path: Path, n_per_class: int, coverage: CoverageGrid,
                 seed: int, unstable_causes: Sequence[str]) -> BalancedSelection:
    """The balanced selection from the labelled rows of ``labels_path``: stable rows against
    the unstable rows of ``unstable_causes``."""
    labels = pq.read_table(labels_path, columns=list(SELECTION_COLUMNS))
    return balanced_selection(labels, n_per_class, coverage, seed, unstable_causes)


def write_steps(labels_path: Path, selection: BalancedSelection, steps_path: Path) -> None:
    """Copy the selected rows of ``labels_path`` (sorted by condition id) into
    ``steps_path`` with ``STEPS_SCHEMA``, one row group of labels at a time."""
    wanted = pa.array(selection.condition_ids, pa.int64())
    chosen = (group.filter(pc.is_in(group["condition_id"], wanted))
              for group in row_groups(labels_path, STEPS_SCHEMA.names))
    write_batches(chosen, STEPS_SCHEMA, steps_path)


def domain_check(model: RobotModel, chosen: pa.Table, psv: PSVParams) -> dict[str, Any]:
    """The selected steps (rows of ``chosen`` with the initial-state columns) whose S1 is
    outside the PSV's domain at t = 0 (``dataset.filters.outside_domain``, checked again on
    the steps themselves): their number, and per posture bound how many."""
    states = np.column_stack([chosen[c].to_numpy() for c in INITIAL_STATE_COLUMNS])
    violated = outside_domain(model, states, psv)
    names, counts = np.unique(violated[violated != ""], return_counts=True)
    return {"n": int(np.sum(violated != "")),
            "by_bound": dict(zip(names.tolist(), counts.tolist(), strict=True))}


def balance_report(selection: BalancedSelection, labels_path: Path, pool: pa.Table,
                   model: RobotModel, psv: PSVParams) -> dict[str, Any]:
    """Counts, whether a class was short, the unstable causes balanced and the unstable rows
    left out per cause, the labelled sample's stable fraction against the paper's,
    per-variable coverage of the selection against the pool, and the selected steps outside
    the PSV's domain at t = 0 (:func:`domain_check`, none when the pool filter held)."""
    labels = pq.read_table(labels_path, columns=list(SELECTION_COLUMNS))
    available = selection.available
    decided = available["stable"] + available["unstable"]
    left_out = sum(selection.left_out.values())
    chosen = pool.filter(pc.is_in(pool["condition_id"],
                                  pa.array(selection.condition_ids, pa.int64())))
    columns = (*INITIAL_STATE_COLUMNS, CAPTURE_RATIO_COLUMN)
    return {
        "n_per_class_requested": selection.n_per_class_requested,
        "n_per_class": selection.n_per_class,
        "n_steps": int(len(selection.condition_ids)),
        "short_of_requested": selection.short,
        "minority_class": min(available, key=available.get) if selection.short else None,
        "unstable_causes": list(selection.unstable_causes),
        "unstable_left_out": selection.left_out,
        "labelled": {"n_rows": len(labels), **available,
                     "failed_excluded": int(np.sum(np.array(labels["status"].to_pylist())
                                                   == "failed"))},
        "stable_fraction_labelled": ((available["stable"] / (decided + left_out))
                                     if decided + left_out else None),
        "paper_stable_fraction": PAPER_STABLE_FRACTION,
        "paper_n_per_class": PAPER_N_PER_CLASS,
        "coverage": coverage_report(chosen, pool, columns),
        "outside_domain": domain_check(model, chosen, psv),
    }
