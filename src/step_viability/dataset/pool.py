"""The pool of section 2.3: the grid of initial conditions, filtered, as a table.

``condition_id`` is the row index of a state in the full grid (:func:`initial_conditions`
order: posture, then velocity), so it names the same state for a given ``dataset.grid``
whatever the filters. The pool table also carries label-free quantities of S1 that the
sampling uses: the whole-body CoM state and the capture ratio d_cp/d_N.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import pyarrow as pa

from step_viability.dataset.filters import (
    FILTER_NAMES,
    capture_ratio,
    com_states,
    filter_masks,
)
from step_viability.dataset.grid import GridParams, grid_postures, initial_conditions
from step_viability.dataset.params import FilterParams
from step_viability.dataset.schema import (
    CAPTURE_RATIO_COLUMN,
    COM_COLUMNS,
    INITIAL_STATE_COLUMNS,
    POOL_SCHEMA,
)
from step_viability.psv.params import PSVParams
from step_viability.robot.model import RobotModel

PAPER_POOL_SIZE = 74_618


def build_pool(grid: GridParams, filters: FilterParams, psv: PSVParams,
               model: RobotModel) -> tuple[pa.Table, dict[str, Any]]:
    """The filtered pool (``POOL_SCHEMA``, sorted by ``condition_id``) of the grid under the
    filters and the step limits of ``psv``, and its report: the
    number of states after the grid and after each filter in turn (``filter_order``), how
    many pass each filter alone, and the pool size against the paper's 74,618."""
    states = initial_conditions(grid, model)
    com = com_states(model, states)
    masks = filter_masks(model, states, filters, psv, com)
    keep = np.ones(len(states), dtype=bool)
    after_each: dict[str, int] = {}
    for name in FILTER_NAMES:
        keep &= masks[name]
        after_each[name] = int(keep.sum())
    ids = np.flatnonzero(keep)
    pool_com = com[ids]
    columns = {"condition_id": ids.astype(np.int64)}
    columns |= {name: states[ids, j] for j, name in enumerate(INITIAL_STATE_COLUMNS)}
    columns |= {name: pool_com[:, j] for j, name in enumerate(COM_COLUMNS)}
    columns[CAPTURE_RATIO_COLUMN] = capture_ratio(pool_com, filters, psv, model.params.g)
    table = pa.table(columns, schema=POOL_SCHEMA)
    report = {
        "grid": grid.model_dump(),
        "filters": filters.model_dump(),
        "step_limits": {"min_com_height": psv.min_com_height,
                        "max_step_length": psv.max_step_length,
                        "min_step_time": psv.step_duration[0],
                        "trunk_range": list(psv.trunk_range)},
        "n_postures": int(len(grid_postures(grid, model.params.l))),
        "n_grid_states": int(len(states)),
        "filter_order": list(FILTER_NAMES),
        "n_after_filter": after_each,
        "n_passing_filter_alone": {name: int(masks[name].sum()) for name in FILTER_NAMES},
        "pool_size": int(len(ids)),
        "paper_pool_size": PAPER_POOL_SIZE,
        "pool_over_paper": len(ids) / PAPER_POOL_SIZE,
    }
    return table, report


def pool_states(table: pa.Table) -> np.ndarray:
    """The initial states S1 of a pool (or label) table as an (n, 10) array."""
    return np.column_stack([table[name].to_numpy() for name in INITIAL_STATE_COLUMNS])
