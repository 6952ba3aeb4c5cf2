"""Rigid heel-strike impact in extended coordinates, with the leg relabelling.

With q_e = (q, x0, y0), D_e the extended mass matrix and E₂ = ∂p_sw/∂q_e, the impact is
a perfectly inelastic collision of the swing foot with the ground; the old stance foot
leaves the ground without an impulse (Westervelt, Grizzle, Koditschek 2003):

    [ D_e   −E₂ᵀ ] [ q̇_e⁺ ]   [ D_e q̇_e⁻ ]
    [ E₂     0   ] [  F   ] = [    0     ]

F is the ground impulse on the landing foot. Relabelling swaps the legs, which in this
project's convention is the reversal of the angle vector:
q⁺ = R q⁻, q̇⁺ = R q̇_e⁺[:5], with R the 5×5 anti-diagonal permutation.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from step_viability.robot.model import N_Q, RobotModel

RELABEL = np.fliplr(np.eye(N_Q))


def relabel(q: np.ndarray) -> np.ndarray:
    """Swap stance and swing legs: (q1, q2, q3, q4, q5) → (q5, q4, q3, q2, q1)."""
    return RELABEL @ np.asarray(q, dtype=float)


def impact_residual(
    model: RobotModel, q: ca.SX, dq_minus: ca.SX, dqe_plus: ca.SX, impulse: ca.SX
) -> ca.SX:
    """Implicit impact equations (9 residuals) for use as NLP constraints.

    The stance foot before impact is at rest, so q̇_e⁻ = (q̇⁻, 0, 0).
    """
    ext_mass = model.ext_mass_matrix(q)
    e2 = model.swing_foot_jacobian(q)
    dqe_minus = ca.vertcat(dq_minus, 0, 0)
    momentum = ca.mtimes(ext_mass, dqe_plus - dqe_minus) - ca.mtimes(e2.T, impulse)
    return ca.vertcat(momentum, ca.mtimes(e2, dqe_plus))


@dataclass(frozen=True)
class ImpactResult:
    """Post-impact state after relabelling, the impulse on the landing foot (Fx, Fy) and the
    velocity (vx, vy) of the foot that lifts off (the old stance foot)."""

    q: np.ndarray
    dq: np.ndarray
    impulse: np.ndarray
    liftoff_velocity: np.ndarray


def impact_map(model: RobotModel, q: np.ndarray, dq: np.ndarray) -> ImpactResult:
    """Apply the heel-strike impact to the pre-impact state (q, q̇) and relabel the legs."""
    ext_mass = np.asarray(model.ext_mass_matrix(q))
    e2 = np.asarray(model.swing_foot_jacobian(q))
    n = ext_mass.shape[0]
    lhs = np.block([[ext_mass, -e2.T], [e2, np.zeros((2, 2))]])
    dqe_minus = np.concatenate([np.asarray(dq, dtype=float), [0.0, 0.0]])
    rhs = np.concatenate([ext_mass @ dqe_minus, [0.0, 0.0]])
    sol = np.linalg.solve(lhs, rhs)
    dqe_plus, impulse = sol[:n], sol[n:]
    return ImpactResult(
        q=relabel(q),
        dq=relabel(dqe_plus[:N_Q]),
        impulse=impulse,
        liftoff_velocity=dqe_plus[N_Q:],
    )
