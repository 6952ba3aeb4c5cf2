"""The three filters of section 2.3 that keep the grid near the stable/unstable border, and
the PSV's domain at t = 0.

1. CoM height:  y_com(S1) > z_min = ``psv.min_com_height``. The paper's threshold is 74% of
   the average CoM height of healthy human gait scaled to the robot by leg length,
   0.74 · k_h · (l1 + l2) with k_h ≈ 0.55 H / 0.53 H ≈ 1.04 the human CoM height over leg
   length (Winter's anthropometric proportions: CoM at about 55% of stature, hip joint at
   53%), i.e. 0.231 m; the PSV problem keeps the CoM above the same height.
2. CoM vertical velocity:  ẏ_com(S1) > v_min (paper: −0.6 m/s).
3. N-step capturability:  |x_cp(S1) − x_foot| ≤ d_N with N = max_capture_steps (paper: 3),
   the point-foot bound of Koolen et al. (``psv.capture_point``), with ℓ_max =
   ``psv.max_step_length`` and Δt_min = ``filters.capture_step_time`` (null:
   ``psv.step_duration[0]``, the full robot's shortest step).

4. PSV domain: S1's posture keeps every posture bound of the PSV problem at t = 0 (the CoM
   floor, the joints above the ground, the knees, the trunk range; ``psv.domain``). A state
   outside it is not labelled: the label would be decided before any planning.

The CoM height floor, the step length and the minimum step time are physical limits of the
robot's step, so each has one home, the ``psv`` section (:class:`PSVParams`), read by both
the PSV problem and these filters.

The CoM of a state is computed per posture: its position depends on q only and its velocity
is linear in q̇ (v = J(q) q̇), so millions of grid states that share a few thousand postures
cost a few thousand CasADi evaluations and one matrix product.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from step_viability.dataset.params import FilterParams
from step_viability.psv.capture_point import capturability_bound, capture_point_offset
from step_viability.psv.domain import domain_violation
from step_viability.psv.params import PSVParams
from step_viability.robot.model import N_Q, RobotModel

FILTER_NAMES = ("com_height", "com_vertical_velocity", "capturability", "psv_domain")


def com_states(model: RobotModel, states: np.ndarray) -> np.ndarray:
    """Whole-body CoM (x, y, vx, vy) of many states at once; shape (n, 4).

    Consecutive rows with the same posture (the grid's order) share one evaluation of the
    CoM position and of its velocity Jacobian.
    """
    states = np.asarray(states, dtype=float)
    if len(states) == 0:
        return np.zeros((0, 4))
    dq = states[:, N_Q:]
    postures, posture_of_row = _postures(states)
    n = len(postures)
    # Columns: q̇ = 0 (position), then q̇ = e_i (position + i-th Jacobian column).
    unit_speeds = np.vstack([np.zeros(N_Q), np.eye(N_Q)])
    mapped = model.com.map(n * len(unit_speeds))
    out = np.asarray(mapped(ca.DM(np.repeat(postures, len(unit_speeds), axis=0).T),
                            ca.DM(np.tile(unit_speeds, (n, 1)).T))).T
    out = out.reshape(n, len(unit_speeds), 4)
    position = out[:, 0, :2]                                   # (n, 2)
    jacobian = out[:, 1:, 2:] - out[:, :1, 2:]                 # (n, N_Q, 2): ∂v/∂q̇_i
    velocity = np.einsum("rj,rjk->rk", dq, jacobian[posture_of_row])
    return np.hstack([position[posture_of_row], velocity])


def capture_ratio(com: np.ndarray, filters: FilterParams, psv: PSVParams,
                  g: float) -> np.ndarray:
    """|x_cp − x_foot| / d_N of CoM states (n, 4): ≤ 1 exactly when the state passes the
    capturability filter; near 1 means near the N-step capturability border."""
    height = np.maximum(com[:, 1], 1e-9)
    cp = np.abs(capture_point_offset(com[:, 0], height, com[:, 2], 0.0, g))
    step_time = (psv.step_duration[0] if filters.capture_step_time is None
                 else filters.capture_step_time)
    bound = capturability_bound(filters.max_capture_steps, height, psv.max_step_length,
                                step_time, g)
    with np.errstate(divide="ignore"):  # a CoM at the ground: d_N = 0, ratio inf
        return cp / bound


def _postures(states: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The distinct consecutive postures of ``states`` (the grid's order) and, per row, the
    index of its posture."""
    q = states[:, :N_Q]
    new_posture = np.concatenate([[True], np.any(q[1:] != q[:-1], axis=1)])
    return q[new_posture], np.cumsum(new_posture) - 1


def outside_domain(model: RobotModel, states: np.ndarray, psv: PSVParams) -> np.ndarray:
    """Per state, the posture bound of the PSV problem that S1 violates at t = 0
    (``psv.domain.POSTURE_ROWS``), or ``""`` inside the PSV's domain; one evaluation per
    distinct consecutive posture."""
    states = np.asarray(states, dtype=float)
    if len(states) == 0:
        return np.zeros(0, dtype=object)
    postures, posture_of_row = _postures(states)
    return domain_violation(model, postures, psv)[posture_of_row]


def filter_masks(model: RobotModel, states: np.ndarray, filters: FilterParams,
                 psv: PSVParams, com: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Boolean mask of each filter (``FILTER_NAMES`` order, each independent), ``psv`` giving
    the step limits (CoM height floor, ℓ_max, Δt_min) and the posture bounds; ``com`` the
    states' :func:`com_states` when already computed."""
    com = com_states(model, states) if com is None else com
    return {
        "com_height": com[:, 1] > psv.min_com_height,
        "com_vertical_velocity": com[:, 3] > filters.min_com_vertical_velocity,
        "capturability": capture_ratio(com, filters, psv, model.params.g) <= 1.0,
        "psv_domain": outside_domain(model, states, psv) == "",
    }
