"""The grid of post-impact initial conditions S1 (paper, section 2.3), in this project's
sign convention (``step_viability.robot.model``).

The paper's five relations, restated for absolute angles from the upward vertical,
counter-clockwise positive, x forward, every leg link oriented foot → hip:

    Q1 ∈ ]−π/2, 0]                 stance tibia between horizontal-forward and vertical
    Q2 ∈ ]Q1, π + Q1]              stance knee flexion Q2 − Q1 ∈ ]0, π]: no hyperextension
    Q3 ∈ ]−π/2, 0]                 trunk not bent backward
    Q4 ∈ ]−α, Q2],  α = arccos(h / (l4 + l5)),  h = l1 cos Q1 + l2 cos Q2 (hip height)
                                   swing femur between the straight swing leg that just
                                   reaches the ground and the stance femur
    Q5 = −arccos((h − l4 cos Q4) / l5)
                                   closure: the swing foot on the ground, behind its knee
    Q̇1 … Q̇5 < 0                   forward motion: every link turns clockwise

and the physical conditions the relations stand for, checked on every grid point: the
swing foot behind the stance foot, swing knee flexion Q4 − Q5 ≥ 0, and the swing foot
leaving the ground (its vertical velocity > 0) — there is no double support except at
the impact. Positions lie on the lattice k·Δq (Δq = 0.3140 rad), velocities on −k·Δv
(Δv = 3 rad/s) down to −max_speed.
"""

from __future__ import annotations

import itertools

import numpy as np

from step_viability.dataset.params import GridParams
from step_viability.robot.model import RobotModel


def _lattice(lo_open: float, hi_closed: float, step: float) -> np.ndarray:
    """Multiples of ``step`` in ]lo_open, hi_closed] (with a 1e-9 tolerance at the ends)."""
    k_lo = int(np.floor(lo_open / step + 1e-9)) + 1
    k_hi = int(np.floor(hi_closed / step + 1e-9))
    return np.arange(k_lo, k_hi + 1) * step


def closure_q5(q1: float, q2: float, q4: float, l: tuple[float, ...]) -> float:
    """Q5 that puts the swing foot on the ground: NaN when it cannot reach it."""
    hip_height = l[0] * np.cos(q1) + l[1] * np.cos(q2)
    c = (hip_height - l[3] * np.cos(q4)) / l[4]
    return float(-np.arccos(c)) if -1.0 <= c <= 1.0 else float("nan")


def grid_postures(grid: GridParams, l: tuple[float, ...]) -> np.ndarray:
    """All lattice postures (Q1..Q5) that satisfy the position relations; shape (n, 5)."""
    step = grid.angle_step
    rows = []
    for q1 in _lattice(-np.pi / 2, 0.0, step):
        for q2 in q1 + _lattice(0.0, np.pi, step):
            hip_height = l[0] * np.cos(q1) + l[1] * np.cos(q2)
            if hip_height <= 0.0:
                continue
            alpha = np.arccos(min(hip_height / (l[3] + l[4]), 1.0))
            for q3 in _lattice(-np.pi / 2, 0.0, step):
                for q4 in _lattice(-alpha, q2, step):
                    q5 = closure_q5(q1, q2, q4, l)
                    if np.isfinite(q5) and q4 - q5 >= 0.0:
                        rows.append((q1, q2, q3, q4, q5))
    return np.asarray(rows, dtype=float).reshape(-1, 5)


def speed_values(grid: GridParams) -> np.ndarray:
    """Joint speeds −Δv, −2Δv, … down to −max_speed."""
    n = int(np.floor(grid.max_speed / grid.speed_step + 1e-9))
    return -grid.speed_step * np.arange(1, n + 1)


def initial_conditions(grid: GridParams, model: RobotModel) -> np.ndarray:
    """Every grid state (Q1..Q5, dQ1..dQ5) meeting the section 2.3 relations; shape (n, 10).

    Rows are ordered by posture then velocity, so the row index is a stable condition id.
    """
    postures = grid_postures(grid, model.params.l)
    speeds = np.array(list(itertools.product(speed_values(grid), repeat=5)), dtype=float)
    states = []
    for q in postures:
        foot = np.asarray(model.swing_foot(q, np.zeros(5))).ravel()
        if foot[0] >= 0.0:
            continue
        jac_y = _swing_foot_vertical_jacobian(model, q)
        lifts = speeds @ jac_y > 0.0
        block = np.hstack([np.repeat(q[None, :], lifts.sum(), axis=0), speeds[lifts]])
        states.append(block)
    return np.vstack(states) if states else np.zeros((0, 10))


def _swing_foot_vertical_jacobian(model: RobotModel, q: np.ndarray) -> np.ndarray:
    """∂y_sw/∂q at q, so that ẏ_sw = J·q̇ (the swing foot's position is linear in q̇)."""
    return np.asarray(model.swing_foot_jacobian(q))[1, :5]
