"""Symbolic rigid-body model of the five-link planar biped, derived with CasADi.

Sign convention (drawn in ``docs/figures/sign_convention.png``, described in ``docs/robot.md``):

* x points forward (the walking direction), y up; the stance foot is the origin.
* ``q_i`` is the absolute angle of link i from the upward vertical, counter-clockwise
  positive. Every leg link is oriented from its foot-side joint to its hip-side joint
  (tibia: foot → knee, femur: knee → hip); the trunk from the hip to its top. With
  e(q) = (−sin q, cos q):

      knee_st = foot_st + l1·e(q1)          hip = knee_st + l2·e(q2)
      top     = hip + l3·e(q3)              knee_sw = hip − l4·e(q4)
      foot_sw = knee_sw − l5·e(q5)

  A link leaning forward has a negative angle; walking forward turns every link clockwise,
  so forward motion has negative angular velocities. Both legs share one orientation, so the
  leg relabelling at heel strike is the reversal (q1, q2, q3, q4, q5) → (q5, q4, q3, q2, q1).
* Knee flexion is ``q2 − q1`` (stance) and ``q4 − q5`` (swing); a knee is hyperextended when
  its flexion is negative.
* Actuated joints (relative angles, torque ``U_k`` acts on θ_k):
  θ1 = q2 − q1 (stance knee), θ2 = q3 − q2 (stance hip), θ3 = q3 − q4 (swing hip),
  θ4 = q4 − q5 (swing knee). The stance ankle is passive. Generalised forces are B·u with
  B = ∂θ/∂qᵀ, so the actuator power is q̇ᵀ B u.

Equations of motion (Lagrange, L = T − V):

    M(q) q̈ + h(q, q̇) = B u,
    M = ∂²T/∂q̇²,   h = (∂(M q̇)/∂q) q̇ − ∂T/∂q + ∂V/∂q.

The extended model adds the stance-foot position (x0, y0) to q (q_e ∈ R⁷) for the impact map.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import casadi as ca
import numpy as np

from step_viability.robot.parameters import RABBIT, RobotParameters

N_Q = 5
N_U = 4
POINT_NAMES = ("foot_st", "knee_st", "hip", "top", "knee_sw", "foot_sw")

# θ = B_T q, B = B_Tᵀ (see module docstring)
_THETA_FROM_Q = np.array(
    [
        [-1.0, 1.0, 0.0, 0.0, 0.0],
        [0.0, -1.0, 1.0, 0.0, 0.0],
        [0.0, 0.0, 1.0, -1.0, 0.0],
        [0.0, 0.0, 0.0, 1.0, -1.0],
    ]
)
ACTUATION_MAP: np.ndarray = _THETA_FROM_Q.T.copy()


def unit(q: ca.SX) -> ca.SX:
    """Direction of a link at absolute angle q from the upward vertical: e(q) = (−sin q, cos q)."""
    return ca.vertcat(-ca.sin(q), ca.cos(q))


def joint_points(q: ca.SX, p: RobotParameters, base: ca.SX | None = None) -> list[ca.SX]:
    """Positions of stance foot, stance knee, hip, trunk top, swing knee and swing foot."""
    l1, l2, l3, l4, l5 = p.l
    foot_st = ca.SX.zeros(2) if base is None else base
    knee_st = foot_st + l1 * unit(q[0])
    hip = knee_st + l2 * unit(q[1])
    top = hip + l3 * unit(q[2])
    knee_sw = hip - l4 * unit(q[3])
    foot_sw = knee_sw - l5 * unit(q[4])
    return [foot_st, knee_st, hip, top, knee_sw, foot_sw]


def link_coms(q: ca.SX, p: RobotParameters, base: ca.SX | None = None) -> list[ca.SX]:
    """Link CoM positions; each CoM lies at distance c_i from the link's proximal joint."""
    _, knee_st, hip, _, knee_sw, _ = joint_points(q, p, base)
    c1, c2, c3, c4, c5 = p.c
    return [
        knee_st - c1 * unit(q[0]),  # stance tibia, measured from the knee
        hip - c2 * unit(q[1]),  # stance femur, from the hip
        hip + c3 * unit(q[2]),  # trunk, from the hip
        hip - c4 * unit(q[3]),  # swing femur, from the hip
        knee_sw - c5 * unit(q[4]),  # swing tibia, from the knee
    ]


def _kinetic_potential(qe: ca.SX, dqe: ca.SX, p: RobotParameters) -> tuple[ca.SX, ca.SX]:
    """T = Σ ½ m_i |v_ci|² + ½ I_i q̇_i²,  V = Σ m_i g y_ci over extended coordinates."""
    q, base = qe[:N_Q], qe[N_Q:]
    coms = link_coms(q, p, base)
    kinetic = 0
    potential = 0
    for i, r in enumerate(coms):
        v = ca.jtimes(r, qe, dqe)
        kinetic += 0.5 * p.m[i] * ca.dot(v, v) + 0.5 * p.inertia[i] * dqe[i] ** 2
        potential += p.m[i] * p.g * r[1]
    return kinetic, potential


@dataclass(frozen=True)
class RobotModel:
    """Numerical CasADi functions of the model (SX-based, cheap to call and to embed).

    Functions (inputs → outputs):
      mass_matrix(q) → M (5×5); bias(q, dq) → h (5); energy(q, dq) → (T, V)
      points(q) → 2×6 joint positions (columns as ``POINT_NAMES``)
      com(q, dq) → (x, y, vx, vy) of the whole body; com_acceleration(q, dq, ddq) → (ax, ay)
      swing_foot(q, dq) → (x, y, vx, vy)
      ext_mass_matrix(q) → D_e (7×7); swing_foot_jacobian(q) → E₂ = ∂p_sw/∂q_e (2×7)
      angular_momentum(q, dq, point) → H about a ground point (stance foot at origin)
    """

    params: RobotParameters
    mass_matrix: ca.Function
    bias: ca.Function
    energy: ca.Function
    points: ca.Function
    com: ca.Function
    com_acceleration: ca.Function
    swing_foot: ca.Function
    ext_mass_matrix: ca.Function
    swing_foot_jacobian: ca.Function
    angular_momentum: ca.Function
    B: np.ndarray


@lru_cache(maxsize=4)
def build_model(p: RobotParameters = RABBIT) -> RobotModel:
    """Derive the equations of motion symbolically and wrap them as CasADi functions."""
    q = ca.SX.sym("q", N_Q)
    dq = ca.SX.sym("dq", N_Q)
    base = ca.SX.sym("base", 2)
    dbase = ca.SX.sym("dbase", 2)
    qe = ca.vertcat(q, base)
    dqe = ca.vertcat(dq, dbase)

    kinetic_e, potential_e = _kinetic_potential(qe, dqe, p)
    ext_mass = ca.hessian(kinetic_e, dqe)[0]
    kinetic = ca.substitute(kinetic_e, ca.vertcat(base, dbase), ca.SX.zeros(4))
    potential = ca.substitute(potential_e, base, ca.SX.zeros(2))
    mass = ca.hessian(kinetic, dq)[0]
    bias = (
        ca.jtimes(ca.mtimes(mass, dq), q, dq)
        - ca.gradient(kinetic, q)
        + ca.gradient(potential, q)
    )

    pts = joint_points(q, p)
    coms = link_coms(q, p)
    m_tot = p.total_mass
    com_pos = sum(p.m[i] * coms[i] for i in range(N_Q)) / m_tot
    com_vel = ca.jtimes(com_pos, q, dq)
    ddq = ca.SX.sym("ddq", N_Q)
    com_acc = ca.jtimes(com_vel, ca.vertcat(q, dq), ca.vertcat(dq, ddq))
    foot_sw = pts[-1]
    foot_sw_vel = ca.jtimes(foot_sw, q, dq)
    foot_sw_ext = joint_points(q, p, base)[-1]

    point = ca.SX.sym("point", 2)
    momentum = 0
    for i, r in enumerate(coms):
        v = ca.jtimes(r, q, dq)
        rel = r - point
        momentum += p.m[i] * (rel[0] * v[1] - rel[1] * v[0]) + p.inertia[i] * dq[i]

    fun = ca.Function
    origin = ca.SX.zeros(2)
    return RobotModel(
        params=p,
        mass_matrix=fun("mass_matrix", [q], [mass]),
        bias=fun("bias", [q, dq], [bias]),
        energy=fun("energy", [q, dq], [kinetic, potential]),
        points=fun("points", [q], [ca.horzcat(*pts)]),
        com=fun("com", [q, dq], [ca.vertcat(com_pos, com_vel)]),
        com_acceleration=fun("com_acceleration", [q, dq, ddq], [com_acc]),
        swing_foot=fun("swing_foot", [q, dq], [ca.vertcat(foot_sw, foot_sw_vel)]),
        ext_mass_matrix=fun("ext_mass_matrix", [q], [ca.substitute(ext_mass, base, origin)]),
        swing_foot_jacobian=fun("swing_foot_jacobian", [q],
                                [ca.substitute(ca.jacobian(foot_sw_ext, qe), base, origin)]),
        angular_momentum=fun("angular_momentum", [q, dq, point], [momentum]),
        B=ACTUATION_MAP,
    )


def forward_dynamics(model: RobotModel, q: np.ndarray, dq: np.ndarray, u: np.ndarray) -> np.ndarray:
    """q̈ = M(q)⁻¹ (B u − h(q, q̇)), numerically (for simulation and tests)."""
    mass = np.asarray(model.mass_matrix(q))
    rhs = model.B @ np.asarray(u, dtype=float) - np.asarray(model.bias(q, dq)).ravel()
    return np.linalg.solve(mass, rhs)
