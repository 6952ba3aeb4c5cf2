"""The PSV's posture bounds, and its domain at t = 0: the states that do not already violate
one of them.

The PSV problem (``transcription.py``) bounds the posture of every node from node 1 on,
each row relaxed by the step's fall slack:

    y_com(q) ≥ min_com_height                       CoM floor
    y_knee_st, y_hip, y_top, y_knee_sw ≥ 0          the joints above the ground
    q2 − q1 ≥ 0,  q4 − q5 ≥ 0                       no knee hyperextension
    lo ≤ Q3 ≤ hi,  (lo, hi) = trunk_range           the trunk range

Every row depends on the posture q alone. **Definition:** a state S1 = (q, q̇) is *outside
the PSV's domain* when its posture q already violates one of these bounds at t = 0. The
first node the rows bind is 12.5–37.5 ms after S1, so such a state could only be labelled
stable by a plan that undoes the violation within the first interval; in practice none is
(docs/psv.md gives the count). This is a definition of the labelled set, not a proof that
such states fall: the pool's fourth filter (``dataset/filters.py``) drops them.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from step_viability.psv.params import PSVParams
from step_viability.robot.model import N_Q, RobotModel

POSTURE_ROWS = ("com_height", "knee_st_height", "hip_height", "top_height", "knee_sw_height",
                "stance_knee", "swing_knee", "trunk_angle")


def posture(model: RobotModel, q: ca.SX, dq: ca.SX) -> list[ca.SX]:
    """The posture quantities of :data:`POSTURE_ROWS` at (q, q̇) (they depend on q only):
    y_com, the heights of the stance knee, hip, trunk top and swing knee (4 rows),
    q2 − q1, q4 − q5 and Q3."""
    return [model.com(q, dq)[1], ca.vec(model.points(q)[1, 1:5]), q[1] - q[0], q[3] - q[4],
            q[2]]


def posture_bounds(psv: PSVParams) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper bounds of the quantities of :data:`POSTURE_ROWS` (in that order)."""
    lo = np.array([psv.min_com_height, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, psv.trunk_range[0]])
    hi = np.array([np.inf] * 7 + [psv.trunk_range[1]])
    return lo, hi


def domain_violation(model: RobotModel, postures: np.ndarray, psv: PSVParams) -> np.ndarray:
    """Per posture (rows of ``postures``, shape (n, 5)), the name of the first posture bound
    of :data:`POSTURE_ROWS` it violates at t = 0, or ``""`` inside the domain."""
    postures = np.atleast_2d(np.asarray(postures, dtype=float))
    if len(postures) == 0:
        return np.zeros(0, dtype=object)
    q = ca.SX.sym("q", N_Q)
    values = ca.Function("posture", [q], [ca.vertcat(*posture(model, q, ca.SX.zeros(N_Q)))])
    table = np.asarray(values.map(len(postures))(ca.DM(postures.T))).T
    lo, hi = posture_bounds(psv)
    outside = (table < lo) | (table > hi)
    first = np.argmax(outside, axis=1)
    names = np.array(POSTURE_ROWS, dtype=object)[first]
    return np.where(outside.any(axis=1), names, "")
