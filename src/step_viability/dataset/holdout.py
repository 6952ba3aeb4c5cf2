"""The held-out set: continuous initial states between the grid points, labelled like the
grid's, which no training table ever holds (docs/holdout.md).

**The region.** The grid of section 2.3 (``dataset.grid``) discretises a continuous region:
the five relations of :mod:`step_viability.dataset.grid` (Q1 ∈ ]−π/2, 0], knee flexion
Q2 − Q1 ∈ ]0, π], Q3 ∈ ]−π/2, 0], Q4 ∈ ]−α, Q2] with α = arccos(h/(l4 + l5)), h = l1 cos Q1 +
l2 cos Q2 > 0, Q5 = −arccos((h − l4 cos Q4)/l5) from the closure, every Q̇ < 0) and the
physical conditions the grid checks on every point (the swing foot behind the stance foot,
swing knee flexion Q4 − Q5 ≥ 0, the swing foot lifting off: ẏ_sw = J_y(q)·q̇ > 0). The
held-out states are drawn **uniformly** from that region intersected with the grid's
**hull**, the box [min, max] of every coordinate over the grid's states (speeds from
−``max_speed`` to −``speed_step``, as on the grid), so they test the states *between*
grid points, not extrapolation. Uniform means uniform in (Q1, Q2, Q3, Q4, Q̇1..Q̇5), Q5
following from the closure: the measure in which the grid is a uniform lattice.

**The draw.** Rejection sampling from the hull: batches of ``BATCH_SIZE`` uniform points of
the nine free coordinates from ``numpy.random.default_rng([dataset.seed, HOLDOUT_STREAM])``,
kept when they meet the relations, the hull in Q5, the physical conditions and every pool
filter of ``dataset.filters.filter_masks`` (the filters of the pool, so the held-out
states come from the same population as the grid's pool). The kept states, in the order
of the draw, are the held-out sequence: its first n are the same for every n, so a larger
set contains a smaller one and resumes its labels.

**The labels** come from the label stage's executor (:func:`label_holdout`, through
``dataset.label_run.label_pool``: the same PSV settings, warm-start library, shards,
resume and fingerprint). Held-out states are not grid rows: their key is ``holdout_id``
(0, 1, … in the order of the draw), a column of its own, so no id can be mistaken for a
grid ``condition_id``; inside the executor (whose items are keyed ``condition_id``) the
id is the held-out index.
"""

from __future__ import annotations

import shutil
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from scipy.spatial import cKDTree

from step_viability.compute.params import ComputeParams
from step_viability.compute.shards import fingerprint_of
from step_viability.dataset.filters import FILTER_NAMES, FilterParams, filter_masks
from step_viability.dataset.grid import GridParams, grid_postures, speed_values
from step_viability.dataset.label_run import label_pool
from step_viability.dataset.schema import ID_COLUMN, INITIAL_STATE_COLUMNS, LABELS_SCHEMA
from step_viability.psv.params import PSVParams
from step_viability.robot.model import N_Q, RobotModel
from step_viability.workspace import read_optional_json, write_json, write_table

HOLDOUT_ID = "holdout_id"
HOLDOUT_STREAM = 3  # default_rng([dataset.seed, 3]), beside the library's streams 1 and 2
BATCH_SIZE = 65_536
SAMPLER_VERSION = 1  # bump when the draw changes: the held-out index then means another state
MAX_DRAWS = 200 * BATCH_SIZE  # a guard: the region is empty or nearly so
CONDITIONS = ("relations", "hull", "swing_foot_behind", "swing_knee", "lift_off")
SAME_STATE_TOLERANCE = 1e-9  # [rad, rad/s]: two states this close in every coordinate are one
HOLDOUT_SCHEMA = pa.schema([pa.field(HOLDOUT_ID, f.type, nullable=False)
                            if f.name == ID_COLUMN else f for f in LABELS_SCHEMA])


@dataclass(frozen=True)
class StateHull:
    """The box [``lows``, ``highs``] of the ten S1 coordinates over the grid's states."""

    lows: np.ndarray
    highs: np.ndarray

    @classmethod
    def of_grid(cls, grid: GridParams, model: RobotModel) -> StateHull:
        """The per-coordinate range of the states of ``initial_conditions(grid, model)``,
        computed from the postures: a posture is on the grid when its swing foot is behind
        and some lattice speed lifts it off, max_{q̇ ∈ lattice} J_y·q̇ = Σ_i max(J_y,i·v_lo,
        J_y,i·v_hi) > 0 (the speeds are independent, each in [v_lo, v_hi])."""
        postures = grid_postures(grid, model.params.l)
        speeds = speed_values(grid)
        v_lo, v_hi = float(speeds.min()), float(speeds.max())
        foot, jac_y = _swing_foot(model, postures, np.zeros_like(postures))
        best_lift = np.maximum(jac_y * v_lo, jac_y * v_hi).sum(axis=1)
        on_grid = postures[(foot[:, 0] < 0.0) & (best_lift > 0.0)]
        if not len(on_grid):
            raise ValueError("the grid has no state: no hull to sample")
        lows = np.r_[on_grid.min(axis=0), np.full(N_Q, v_lo)]
        highs = np.r_[on_grid.max(axis=0), np.full(N_Q, v_hi)]
        return cls(lows, highs)

    def contains(self, states: np.ndarray) -> np.ndarray:
        return np.all((states >= self.lows) & (states <= self.highs), axis=1)


def _swing_foot(model: RobotModel, q: np.ndarray,
                dq: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The swing foot's (x, y, ẋ, ẏ) (n, 4) and ∂y_sw/∂q (n, 5) of many states at once."""
    n = len(q)
    if n == 0:
        return np.zeros((0, 4)), np.zeros((0, N_Q))
    foot = np.asarray(model.swing_foot.map(n)(ca.DM(q.T), ca.DM(dq.T))).T
    jacobian = np.asarray(model.swing_foot_jacobian.map(n)(ca.DM(q.T)))  # (2, 7n)
    jac_y = jacobian[1].reshape(n, -1)[:, :N_Q]
    return foot, jac_y


def closure(q1: np.ndarray, q2: np.ndarray, q4: np.ndarray,
            l: Sequence[float]) -> np.ndarray:
    """Q5 = −arccos((h − l4 cos Q4)/l5), h = l1 cos Q1 + l2 cos Q2: the swing foot on the
    ground (``grid.closure_q5`` for arrays); NaN where the foot cannot reach it."""
    c = (l[0] * np.cos(q1) + l[1] * np.cos(q2) - l[3] * np.cos(q4)) / l[4]
    with np.errstate(invalid="ignore"):
        return np.where(np.abs(c) <= 1.0, -np.arccos(np.clip(c, -1.0, 1.0)), np.nan)


def relations_mask(states: np.ndarray, l: Sequence[float]) -> np.ndarray:
    """The five relations of section 2.3 (module docstring) on states (n, 10), Q5 included."""
    q1, q2, q3, q4, q5 = states[:, :N_Q].T
    hip_height = l[0] * np.cos(q1) + l[1] * np.cos(q2)
    with np.errstate(invalid="ignore"):
        alpha = np.arccos(np.minimum(hip_height / (l[3] + l[4]), 1.0))
        expected_q5 = closure(q1, q2, q4, l)
    return ((q1 > -np.pi / 2) & (q1 <= 0.0) & (q2 - q1 > 0.0) & (q2 - q1 <= np.pi)
            & (q3 > -np.pi / 2) & (q3 <= 0.0) & (hip_height > 0.0)
            & (q4 > -alpha) & (q4 <= q2) & np.isfinite(q5)
            & np.isclose(q5, expected_q5, rtol=0.0, atol=1e-9)
            & np.all(states[:, N_Q:] < 0.0, axis=1))


def physical_masks(model: RobotModel, states: np.ndarray) -> dict[str, np.ndarray]:
    """The grid's physical conditions on states (n, 10): the swing foot behind the stance
    foot (x_sw < 0), no swing-knee hyperextension (Q4 − Q5 ≥ 0), lift-off (ẏ_sw > 0)."""
    foot, _ = _swing_foot(model, states[:, :N_Q], states[:, N_Q:])
    return {"swing_foot_behind": foot[:, 0] < 0.0,
            "swing_knee": states[:, 3] - states[:, 4] >= 0.0,
            "lift_off": foot[:, 3] > 0.0}


def _draw(rng: np.random.Generator, hull: StateHull, n: int, l: Sequence[float]) -> np.ndarray:
    """``n`` uniform points of the hull's nine free coordinates, Q5 from the closure."""
    free = [0, 1, 2, 3, 5, 6, 7, 8, 9]
    states = np.empty((n, 2 * N_Q))
    states[:, free] = hull.lows[free] + rng.random((n, len(free))) * (hull.highs[free]
                                                                      - hull.lows[free])
    states[:, 4] = closure(states[:, 0], states[:, 1], states[:, 3], l)
    return states


@dataclass(frozen=True)
class HoldoutDraw:
    """The first ``len(states)`` held-out states (n, 10) in the order of the draw, and how
    many points were drawn and how many passed each condition and filter in turn."""

    states: np.ndarray
    n_drawn: int
    n_after: dict[str, int]


def sample_holdout_states(n: int, grid: GridParams, filters: FilterParams, psv: PSVParams,
                          model: RobotModel, seed: int) -> HoldoutDraw:
    """The first ``n`` states of the held-out sequence (module docstring) for the grid, the
    pool filters and the PSV limits ``psv`` (those the filters read), seeded by ``seed``
    (``dataset.seed``)."""
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    hull = StateHull.of_grid(grid, model)
    l = model.params.l
    rng = np.random.default_rng([seed, HOLDOUT_STREAM])
    kept: list[np.ndarray] = []
    n_kept = n_drawn = 0
    counts = dict.fromkeys((*CONDITIONS, *FILTER_NAMES), 0)
    while n_kept < n:
        if n_drawn >= MAX_DRAWS:
            raise RuntimeError(f"{n_drawn} draws gave {n_kept} held-out states of {n}: the "
                               "filters leave (almost) nothing of the grid's region")
        states = _draw(rng, hull, BATCH_SIZE, l)
        n_drawn += BATCH_SIZE
        keep = np.ones(len(states), dtype=bool)
        stages = {"relations": lambda s: relations_mask(s, l), "hull": hull.contains}
        for name, mask_of in stages.items():
            keep[keep] = mask_of(states[keep])
            counts[name] += int(keep.sum())
        for masks_of in (lambda s: physical_masks(model, s),
                         lambda s: filter_masks(model, s, filters, psv)):
            here = np.flatnonzero(keep)
            alive = np.ones(len(here), dtype=bool)
            for name, mask in masks_of(states[here]).items():  # in turn, as the pool's
                alive &= mask
                counts[name] = counts.get(name, 0) + int(alive.sum())
            keep[here[~alive]] = False
        kept.append(states[keep])
        n_kept += int(keep.sum())
    states = np.vstack(kept)[:n] if kept else np.zeros((0, 2 * N_Q))
    return HoldoutDraw(states=states, n_drawn=n_drawn, n_after=counts)


def holdout_table(states: np.ndarray) -> pa.Table:
    """A pool-like table of held-out states for the label executor: ``condition_id`` holds
    the held-out index 0..n−1 (the executor's key), then the S1 columns."""
    columns = {ID_COLUMN: pa.array(np.arange(len(states), dtype=np.int64))}
    columns |= {name: pa.array(states[:, j]) for j, name in enumerate(INITIAL_STATE_COLUMNS)}
    return pa.table(columns)


def sampler_fingerprint(grid: GridParams, filters: FilterParams, psv: PSVParams,
                        seed: int) -> str:
    """What the held-out index means: the grid (its hull), the filters and the PSV limits
    they read, the seed and the sampler's version. Shards of another sampler are deleted
    before labelling (the executor's own fingerprint covers the labelling only)."""
    return fingerprint_of(grid, filters, psv, {"seed": seed, "stream": HOLDOUT_STREAM,
                                               "batch": BATCH_SIZE,
                                               "version": SAMPLER_VERSION})


def label_holdout(states: np.ndarray, n_decided: int, psv: PSVParams, grid: GridParams,
                  compute: ComputeParams, directory: Path, output_path: Path,
                  sampler: str, progress: bool = True,
                  library_path: Path | None = None) -> dict[str, Any]:
    """Label the held-out states in their order until ``n_decided`` have a label (stable or
    unstable), through ``label_pool`` (shards in ``directory/shards``: resumable), and
    write every labelled row, failed ones included, to ``output_path``
    (``HOLDOUT_SCHEMA``: ``holdout_id`` instead of ``condition_id``, sorted) and the wall
    times to ``directory/timing.parquet``. A failed row is replaced by the next state of
    the sequence (``states`` holds the reserve). ``sampler`` (:func:`sampler_fingerprint`)
    is kept in ``directory/sampler.json``: shards of another sampler are deleted first.
    Returns the counts and how many rows were resumed and computed."""
    shard_dir = directory / "shards"
    marker = directory / "sampler.json"
    previous = read_optional_json(marker)
    if previous is None or previous.get("fingerprint") != sampler:
        shutil.rmtree(shard_dir, ignore_errors=True)
    write_json({"fingerprint": sampler}, marker)
    if n_decided == 0:
        write_table(HOLDOUT_SCHEMA.empty_table(), output_path)
        write_table(pa.table({HOLDOUT_ID: pa.array([], pa.int64()),
                              "status": pa.array([], pa.string()),
                              "wall_time_s": pa.array([], pa.float64())}),
                    directory / "timing.parquet")
        return {"n_labelled": 0, "n_failed": 0, "n_resumed": 0, "n_computed": 0}
    table = holdout_table(states)
    labels_tmp, timing_tmp = directory / "labels.tmp.parquet", directory / "timing.tmp.parquet"
    n_items, n_resumed, n_computed = n_decided, None, 0
    while True:
        if n_items > len(states):
            raise RuntimeError(f"{n_items - n_decided} held-out states failed: the reserve of "
                               f"{len(states) - n_decided} is spent")
        run = label_pool(table, np.arange(n_items), psv, grid, compute, shard_dir, labels_tmp,
                         timing_tmp, progress=progress, library_path=library_path)
        n_resumed = run.summary.n_resumed if n_resumed is None else n_resumed
        n_computed += run.summary.n_computed
        status = pq.read_table(labels_tmp, columns=["status"])["status"].to_pylist()
        n_failed = status.count("failed")
        if n_items - n_failed >= n_decided:
            break
        n_items = n_decided + n_failed
    labels = pq.read_table(labels_tmp)
    check_states(labels, states)
    write_table(labels.rename_columns([HOLDOUT_ID if c == ID_COLUMN else c
                                       for c in labels.column_names]), output_path,
                HOLDOUT_SCHEMA)
    timing = pq.read_table(timing_tmp)
    write_table(timing.rename_columns([HOLDOUT_ID if c == ID_COLUMN else c
                                       for c in timing.column_names]),
                directory / "timing.parquet")
    labels_tmp.unlink()
    timing_tmp.unlink()
    return {"n_labelled": n_items, "n_failed": n_failed, "n_resumed": n_resumed,
            "n_computed": n_computed}


def check_states(labels: pa.Table, states: np.ndarray) -> None:
    """Every labelled row's S1 is its held-out state (the id indexes ``states``); raises
    ``ValueError`` otherwise (shards of another draw)."""
    ids = labels[ID_COLUMN].to_numpy()
    labelled = table_states(labels)
    if not np.array_equal(labelled, states[ids]):
        raise ValueError("held-out shards hold other states than the draw: delete "
                         "data/holdout/shards and run the stage again")


def table_states(table: pa.Table) -> np.ndarray:
    """The S1 states (n, 10) of a table with the S1 columns."""
    return np.column_stack([table[name].to_numpy() for name in INITIAL_STATE_COLUMNS])


def shared_states(states: np.ndarray, others: np.ndarray,
                  tolerance: float = SAME_STATE_TOLERANCE) -> np.ndarray:
    """For each of ``states`` (n, 10), whether one of ``others`` (m, 10) is the same state:
    every coordinate within ``tolerance`` (Chebyshev distance ≤ tolerance)."""
    states, others = np.atleast_2d(states), np.atleast_2d(others)
    if not len(states) or not len(others):
        return np.zeros(len(states), dtype=bool)
    distance, _ = cKDTree(others).query(states, k=1, p=np.inf,
                                        distance_upper_bound=2 * tolerance)
    return distance <= tolerance


def lattice_offsets(states: np.ndarray, grid: GridParams) -> np.ndarray:
    """How far each state's nine free coordinates lie from the nearest lattice value, in
    lattice steps (n, 9; 0 on a grid value, at most 0.5): Q1..Q4 over ``angle_step``,
    Q̇1..Q̇5 over ``speed_step``."""
    free = np.hstack([states[:, :4] / grid.angle_step, states[:, N_Q:] / grid.speed_step])
    return np.abs(free - np.rint(free))


def holdout_report(draw: HoldoutDraw, labels_path: Path, grid: GridParams,
                   training: dict[str, np.ndarray]) -> dict[str, Any]:
    """The held-out set's figures: the draw (points drawn, left after each condition and
    filter in turn), the labels (per status and, when the rows have one, per cause), how far
    the states lie from the lattice, and for each training table (name → its S1 states)
    how many held-out states it holds (0 by construction; the scoring stage refuses any)."""
    labels = pq.read_table(labels_path)
    status = labels["status"].to_pylist()
    causes: dict[str, int] | None = None
    if "cause" in labels.column_names:
        causes = {}
        for s, c in zip(status, labels["cause"].to_pylist(), strict=True):
            if s == "unstable":
                causes[c or "none"] = causes.get(c or "none", 0) + 1
    states = table_states(labels)
    offsets = lattice_offsets(states, grid)
    return {
        "n_drawn": draw.n_drawn,
        "n_after": draw.n_after,
        "order": [*CONDITIONS, *FILTER_NAMES],
        "acceptance": draw.n_after[FILTER_NAMES[-1]] / draw.n_drawn if draw.n_drawn else None,
        "n_labelled": len(labels),
        "counts": {name: status.count(name) for name in ("stable", "unstable", "failed")},
        "unstable_causes": causes,
        "lattice_offset": {"min": float(offsets.min()) if offsets.size else None,
                           "median": float(np.median(offsets)) if offsets.size else None,
                           "share_on_lattice_in_some_coordinate":
                               float(np.mean(np.any(offsets < 1e-6, axis=1)))
                               if len(offsets) else None},
        "in_training_tables": {name: int(shared_states(states, other).sum())
                               for name, other in training.items()},
    }
