"""The rigid-body model: mass matrix, energy balance, passive simulation, impact map."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from step_viability.robot.impact import impact_map, relabel
from step_viability.robot.model import ACTUATION_MAP, N_Q, build_model, forward_dynamics


@pytest.fixture(scope="module")
def model():
    return build_model()


def _random_states(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray]:
    return rng.uniform(-np.pi, np.pi, (n, N_Q)), rng.uniform(-8.0, 8.0, (n, N_Q))


def test_mass_matrix_is_symmetric_positive_definite(model):
    rng = np.random.default_rng(0)
    for q in _random_states(rng, 200)[0]:
        mass = np.asarray(model.mass_matrix(q))
        np.testing.assert_allclose(mass, mass.T, rtol=0, atol=1e-15)
        assert np.linalg.eigvalsh(mass).min() > 1e-5


def test_standing_robot_has_the_table_1_com_height(model):
    # upright: stance leg and trunk vertical, swing leg vertical beside it
    com = np.asarray(model.com(np.zeros(N_Q), np.zeros(N_Q))).ravel()
    p = model.params
    expected = (p.m[0] * (p.l[0] - p.c[0]) + p.m[1] * (p.l[0] + p.l[1] - p.c[1])
                + p.m[2] * (p.l[0] + p.l[1] + p.c[2]) + p.m[3] * (p.l[0] + p.l[1] - p.c[3])
                + p.m[4] * (p.l[0] + p.l[1] - p.l[3] - p.c[4])) / p.total_mass
    assert com[1] == pytest.approx(expected, rel=1e-12)
    assert com[0] == pytest.approx(0.0, abs=1e-15)


def test_power_balance_matches_actuator_power(model):
    """dE/dt = q̇ᵀ B u along the dynamics; catches almost any error in M or h."""
    q, dq, ddq = (ca.SX.sym(n, N_Q) for n in ("q", "dq", "ddq"))
    kinetic, potential = model.energy(q, dq)
    energy = kinetic + potential
    power = ca.Function("power", [q, dq, ddq],
                        [ca.dot(ca.gradient(energy, q), dq) + ca.dot(ca.gradient(energy, dq), ddq)])
    rng = np.random.default_rng(1)
    for q0, dq0 in zip(*_random_states(rng, 100), strict=True):
        u = rng.uniform(-11.3, 11.3, 4)
        acc = forward_dynamics(model, q0, dq0, u)
        expected = dq0 @ ACTUATION_MAP @ u
        actual = float(power(q0, dq0, acc))
        assert actual == pytest.approx(expected, rel=1e-9, abs=1e-12)


def test_actuation_map_acts_on_relative_joint_angles():
    # B maps joint torques to generalised forces; B ᵀ maps q to the joint angles
    theta = ACTUATION_MAP.T @ np.array([1.0, 2.0, 3.0, 4.0, 5.0])
    np.testing.assert_allclose(theta, [2 - 1, 3 - 2, 3 - 4, 4 - 5])


def test_passive_simulation_conserves_energy(model):
    q = np.array([0.1, 0.35, -0.2, -0.1, -0.45])
    dq = np.array([-1.0, -1.5, -0.5, -2.0, -1.0])
    x = np.concatenate([q, dq])
    zero = np.zeros(4)

    def f(state):
        acc = forward_dynamics(model, state[:N_Q], state[N_Q:], zero)
        return np.concatenate([state[N_Q:], acc])

    def total_energy(state):
        return float(sum(model.energy(state[:N_Q], state[N_Q:])))

    e0 = total_energy(x)
    dt = 1e-4
    for _ in range(2000):  # 0.2 s
        k1 = f(x)
        k2 = f(x + dt / 2 * k1)
        k3 = f(x + dt / 2 * k2)
        k4 = f(x + dt * k3)
        x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    assert abs(total_energy(x) - e0) < 1e-6 * abs(e0)
    assert np.max(np.abs(x[:N_Q] - q)) > 0.05  # it did move


@pytest.fixture(scope="module")
def impact_case(model):
    # a touchdown posture: swing foot on the ground ahead, falling forward
    q = np.array([-0.3, 0.05, -0.2, 0.25, 0.3])
    # put the swing foot exactly on the ground by adjusting q5
    hip = np.asarray(model.points(q))[:, 2]
    q[4] = np.arccos((hip[1] - 0.15 * np.cos(q[3])) / 0.15)
    dq = np.array([-2.0, -1.0, -0.5, 1.5, 0.8])
    return q, dq, impact_map(model, q, dq)


def test_impact_posture_is_a_touchdown(model, impact_case):
    q, _, _ = impact_case
    foot = np.asarray(model.swing_foot(q, np.zeros(N_Q))).ravel()
    assert foot[1] == pytest.approx(0.0, abs=1e-12)
    assert foot[0] > 0.05


def test_impact_conserves_angular_momentum_about_the_landing_foot(model, impact_case):
    q, dq, result = impact_case
    landing = np.asarray(model.swing_foot(q, dq)).ravel()[:2]
    before = float(model.angular_momentum(q, dq, landing))
    after = float(model.angular_momentum(result.q, result.dq, np.zeros(2)))
    assert after == pytest.approx(before, rel=1e-9)
    assert abs(before) > 1e-2


def test_impact_leaves_the_landing_foot_at_rest_and_relabels(model, impact_case):
    q, dq, result = impact_case
    ext_mass = np.asarray(model.ext_mass_matrix(q))
    e2 = np.asarray(model.swing_foot_jacobian(q))
    dqe_plus = np.concatenate([relabel(result.dq), result.liftoff_velocity])
    np.testing.assert_allclose(e2 @ dqe_plus, 0.0, atol=1e-12)
    # momentum jump equals the impulse: D_e (q̇⁺ − q̇⁻) = E₂ᵀ F
    dqe_minus = np.concatenate([dq, [0.0, 0.0]])
    np.testing.assert_allclose(ext_mass @ (dqe_plus - dqe_minus), e2.T @ result.impulse,
                               atol=1e-12)
    np.testing.assert_array_equal(result.q, q[::-1])
    # after relabelling the old stance foot is the swing foot, seen from the new stance foot
    landing = np.asarray(model.swing_foot(q, dq)).ravel()[:2]
    new_swing = np.asarray(model.swing_foot(result.q, result.dq)).ravel()
    np.testing.assert_allclose(new_swing[:2], -landing, atol=1e-12)
    np.testing.assert_allclose(new_swing[2:], result.liftoff_velocity, atol=1e-12)
    hip_before = np.asarray(model.points(q))[:, 2]
    hip_after = np.asarray(model.points(result.q))[:, 2]
    np.testing.assert_allclose(hip_after, hip_before - landing, atol=1e-12)
    assert result.impulse[1] > 0  # the ground pushes the landing foot up
