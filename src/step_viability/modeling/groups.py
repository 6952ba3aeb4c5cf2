"""Groups of grid states for cross-validation (``cv.groups``), and how much a split leaks
through the lattice: the share of held-out states with a grid neighbour in their training
folds.

**The lattice.** A grid state S1 = (Q1..Q5, Q̇1..Q̇5) has nine free coordinates on the lattice
of section 2.3: the positions Q1..Q4 on k·Δq and the speeds Q̇1..Q̇5 on k·Δv; Q5 follows from
the closure (the swing foot on the ground), so it is not a lattice coordinate. A state's
lattice index is

    k_j = round(Q_j / Δq)  (j = 1..4),     k_{4+j} = round(Q̇_j / Δv)  (j = 1..5),

with Δq = ``dataset.grid.angle_step`` and Δv = ``dataset.grid.speed_step``. Two states are
**grid neighbours** when their indices differ by exactly one in exactly one coordinate
(‖k − k'‖₁ = 1): one lattice step in one coordinate, the other eight equal.

**Groups** (``cv.groups``), each a partition of the rows that grouped K-fold keeps whole:

- ``none``: no groups; stratified K-fold on the labels (the paper's, and today's default);
- ``posture``: g = (k_1, k_2, k_3, k_4), every speed of one posture together. Neighbours
  that differ in a speed share a group; neighbours that differ in a position do not;
- ``block``: g = (⌊k_1/b⌋, …, ⌊k_9/b⌋), cubes of b = ``cv.block_size`` lattice steps a side
  in all nine coordinates. A neighbour pair straddles a block face with probability 1/b per
  coordinate (for b ≥ 2), so the larger b, the fewer pairs split, and the fewer groups.

No partition of a connected lattice into several folds keeps every neighbour pair
together, so :func:`neighbour_share` measures the leak instead: with f(i) the fold that
holds row i out,

    leak = (1/n) · #{ i : ∃ j neighbour of i with f(j) ≠ f(i) },

the share of held-out states that have a grid neighbour among their training rows (beside
it, the share with a neighbour in the same fold and the share with any neighbour in the
table at all, the ceiling of the leak).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
import numpy.typing as npt
import pandas as pd
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from step_viability.dataset.schema import ID_COLUMN, INITIAL_STATE_COLUMNS
from step_viability.modeling.bootstrap import metrics_with_intervals
from step_viability.modeling.cross_validation import assign_folds, cross_validate
from step_viability.modeling.estimators import make_forest
from step_viability.modeling.params import CrossValidationParams, ForestParams, GroupScheme
from step_viability.paths import PathTable

GROUP_SCHEMES: tuple[GroupScheme, ...] = ("none", "posture", "block")
# The lattice coordinates among the ten S1 columns: Q1..Q4 (positions), Q̇1..Q̇5 (speeds).
POSITION_COLUMNS = (0, 1, 2, 3)
SPEED_COLUMNS = (5, 6, 7, 8, 9)
N_LATTICE = len(POSITION_COLUMNS) + len(SPEED_COLUMNS)
IntArray = npt.NDArray[np.int64]


def lattice_indices(states: np.ndarray, angle_step: float, speed_step: float) -> IntArray:
    """The nine lattice indices k of every state (n, 10) → (n, 9) (module docstring):
    positions Q1..Q4 over ``angle_step``, speeds over ``speed_step``, rounded."""
    states = np.atleast_2d(np.asarray(states, dtype=float))
    positions = states[:, POSITION_COLUMNS] / angle_step
    speeds = states[:, SPEED_COLUMNS] / speed_step
    return np.rint(np.hstack([positions, speeds])).astype(np.int64)


def _row_keys(rows: IntArray) -> IntArray:
    """One integer per distinct row of ``rows`` (n, m): its rank among the distinct rows."""
    if len(rows) == 0:
        return np.zeros(0, dtype=np.int64)
    return np.unique(rows, axis=0, return_inverse=True)[1].ravel().astype(np.int64)


def state_groups(indices: IntArray, scheme: GroupScheme, block_size: int = 2) -> IntArray | None:
    """The group of every row of lattice ``indices`` (n, 9) under ``scheme`` (module
    docstring), as integers 0..G−1; ``None`` for ``none``."""
    if scheme == "none":
        return None
    if scheme == "posture":
        return _row_keys(indices[:, :len(POSITION_COLUMNS)])
    if scheme == "block":
        if block_size < 1:
            raise ValueError(f"cv.block_size must be >= 1, got {block_size}")
        return _row_keys(np.floor_divide(indices, block_size))
    raise ValueError(f"unknown cv.groups {scheme!r}: use one of {', '.join(GROUP_SCHEMES)}")


def _encode(indices: IntArray, low: IntArray, span: IntArray) -> IntArray:
    """Mixed-radix code of every row (shifted by ``low``, radices ``span``): equal codes ⇔
    equal rows inside the box."""
    weights = np.cumprod(np.r_[1, span[:-1]]).astype(np.int64)
    return (indices - low) @ weights


def neighbour_share(indices: IntArray, folds: np.ndarray) -> dict[str, Any]:
    """The leak of the split ``folds`` (fold per row) over rows with lattice ``indices``
    (n, 9), module docstring: the share of rows with a grid neighbour in another fold
    (``share_with_neighbour_in_training``), in the same fold, and anywhere in the table,
    with the counts."""
    indices = np.asarray(indices, dtype=np.int64)
    folds = np.asarray(folds)
    n = len(indices)
    if n == 0:
        return {"n": 0, "n_with_neighbour_in_training": 0, "share_with_neighbour_in_training":
                None, "share_with_neighbour_in_same_fold": None, "share_with_neighbour": None}
    low = indices.min(axis=0) - 1
    span = indices.max(axis=0) - low + 2          # room for ±1 on both sides
    codes = _encode(indices, low, span)
    if len(np.unique(codes)) != n:
        raise ValueError("two rows share one lattice point: the neighbour share needs "
                         "distinct states")
    order = np.argsort(codes)
    sorted_codes, sorted_folds = codes[order], folds[order]
    in_training = np.zeros(n, dtype=bool)
    in_same_fold = np.zeros(n, dtype=bool)
    for axis in range(indices.shape[1]):
        for step in (-1, 1):
            shifted = indices.copy()
            shifted[:, axis] += step
            neighbour = _encode(shifted, low, span)
            position = np.clip(np.searchsorted(sorted_codes, neighbour), 0, n - 1)
            found = sorted_codes[position] == neighbour
            other_fold = sorted_folds[position]
            in_training |= found & (other_fold != folds)
            in_same_fold |= found & (other_fold == folds)
    return {
        "n": n,
        "n_with_neighbour_in_training": int(in_training.sum()),
        "share_with_neighbour_in_training": float(in_training.mean()),
        "share_with_neighbour_in_same_fold": float(in_same_fold.mean()),
        "share_with_neighbour": float((in_training | in_same_fold).mean()),
    }


def table_states(path: Any, ids: np.ndarray) -> np.ndarray:
    """The S1 states (n, 10) of the rows ``ids`` (in that order) of a table keyed by
    ``condition_id`` (``data/steps.parquet``)."""
    table = pq.read_table(path, columns=[ID_COLUMN, *INITIAL_STATE_COLUMNS])
    positions = pc.index_in(pa.array(np.asarray(ids, dtype=np.int64)), table[ID_COLUMN])
    if positions.null_count:
        raise ValueError(f"{path}: some rows of the design are not in the step table")
    rows = table.take(positions)
    return np.column_stack([rows[c].to_numpy() for c in INITIAL_STATE_COLUMNS])


def design_groups(layout: PathTable, ids: np.ndarray, cv: CrossValidationParams,
                  angle_step: float, speed_step: float) -> IntArray | None:
    """The ``cv.groups`` group of every design row ``ids`` (condition ids), from its S1 in
    ``data/steps.parquet`` on the lattice of ``angle_step`` and ``speed_step``
    (``dataset.grid``); ``None`` (nothing read) for ``none``."""
    if cv.groups == "none":
        return None
    indices = lattice_indices(table_states(layout.steps, ids), angle_step, speed_step)
    return state_groups(indices, cv.groups, cv.block_size)


def scheme_comparison(designs: Mapping[str, pd.DataFrame], y: np.ndarray, indices: IntArray,
                      cv: CrossValidationParams, model: ForestParams, threshold: float,
                      n_boot: int, seed: int, n_jobs: int = 1) -> dict[str, Any]:
    """Every model of ``designs`` (name → design matrix, rows in the order of ``y`` and of
    the lattice ``indices``) cross-validated under each scheme of :data:`GROUP_SCHEMES`
    (``cv.n_splits``, ``cv.seed``, ``cv.block_size``), on the forest of ``model``: per
    scheme the number of groups, the fold sizes, the leak (:func:`neighbour_share`) and
    per model the out-of-fold metrics at ``threshold`` with bootstrap 95% intervals."""
    out: dict[str, Any] = {}
    for scheme in GROUP_SCHEMES:
        settings = cv.model_copy(update={"groups": scheme})
        groups = state_groups(indices, scheme, cv.block_size)
        folds = assign_folds(y, settings, groups)
        out[scheme] = {
            "n_groups": int(len(y) if groups is None else len(np.unique(groups))),
            "fold_sizes": np.bincount(folds, minlength=cv.n_splits).tolist(),
            "fold_stable_fractions": [float(np.mean(y[folds == f])) for f in
                                      range(cv.n_splits)],
            "leak": neighbour_share(indices, folds),
            "models": {},
        }
        for name, X in designs.items():
            oof = cross_validate(X, y, make_forest(model, n_jobs), folds).oof
            out[scheme]["models"][name] = metrics_with_intervals(
                oof["y_true"].to_numpy(), oof["p_stable"].to_numpy(), threshold, n_boot, seed)
    return out
