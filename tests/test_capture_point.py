"""Capture point and N-step capturability (Koolen et al. 2012) on the linear inverted pendulum."""

from __future__ import annotations

import math

import numpy as np
import pytest

from step_viability.psv.capture_point import (
    capturability_bound,
    capture_point,
    natural_frequency,
    steps_to_capture,
)

Z = 0.3
G = 9.81


def _simulate_lip(x: float, v: float, foot: float, duration: float, dt: float = 1e-4):
    """RK4 of ẍ = ω² (x − foot); returns the final (x, v)."""
    omega2 = G / Z

    def f(state):
        return np.array([state[1], omega2 * (state[0] - foot)])

    state = np.array([x, v])
    for _ in range(int(round(duration / dt))):
        k1 = f(state)
        k2 = f(state + dt / 2 * k1)
        k3 = f(state + dt / 2 * k2)
        k4 = f(state + dt * k3)
        state = state + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return state


def test_capture_point_formula():
    omega = math.sqrt(G / Z)
    assert natural_frequency(Z, G) == pytest.approx(omega)
    assert capture_point(0.1, Z, 0.5, G) == pytest.approx(0.1 + 0.5 / omega)


def test_pendulum_started_at_its_capture_point_stays_there():
    x0, v0 = -0.05, 0.4
    cp = capture_point(x0, Z, v0, G)
    for duration in (0.2, 0.5, 1.0):
        x, v = _simulate_lip(x0, v0, foot=cp, duration=duration)
        assert capture_point(x, Z, v, G) == pytest.approx(cp, abs=1e-9)
    x, v = _simulate_lip(x0, v0, foot=cp, duration=1.0)
    assert abs(x - cp) < abs(x0 - cp) * 0.01  # the CoM comes to rest over the foot


def test_capture_point_diverges_from_any_other_foot():
    x0, v0, foot = 0.0, 0.4, 0.05
    cp0 = capture_point(x0, Z, v0, G)
    x, v = _simulate_lip(x0, v0, foot=foot, duration=0.3)
    expected = foot + (cp0 - foot) * math.exp(natural_frequency(Z, G) * 0.3)
    assert capture_point(x, Z, v, G) == pytest.approx(expected, rel=1e-9)


@pytest.mark.parametrize("n_steps", [0, 1, 2, 3, 7])
def test_capturability_bound_matches_step_recursion(n_steps):
    """d_N = b (d_{N−1} + ℓ_max), d_0 = 0: the farthest capture point one step of at most ℓ_max
    taken after Δt_min can bring within d_{N−1}."""
    l_max, dt_min = 0.3, 0.2
    b = math.exp(-natural_frequency(Z, G) * dt_min)
    d = 0.0
    for _ in range(n_steps):
        d = b * (d + l_max)
    assert capturability_bound(n_steps, Z, l_max, dt_min, G) == pytest.approx(d, rel=1e-12)
    assert capturability_bound(math.inf, Z, l_max, dt_min, G) == pytest.approx(
        l_max / (math.exp(natural_frequency(Z, G) * dt_min) - 1))


def test_state_on_the_bound_is_captured_by_simulated_steps():
    """Start with the capture point at d_N; stepping ℓ_max every Δt_min puts it on a foot."""
    l_max, dt_min, n = 0.25, 0.15, 3
    d_n = capturability_bound(n, Z, l_max, dt_min, G)
    omega = natural_frequency(Z, G)
    x, v, foot = 0.0, d_n * omega, 0.0  # capture point at foot + d_N
    for _ in range(n):
        x, v = _simulate_lip(x, v, foot, dt_min)
        foot += l_max
    assert capture_point(x, Z, v, G) == pytest.approx(foot, abs=1e-8)


def test_steps_to_capture():
    l_max, dt_min = 0.3, 0.2
    d2 = capturability_bound(2, Z, l_max, dt_min, G)
    assert steps_to_capture(0.0, Z, l_max, dt_min, g=G) == 0
    assert steps_to_capture(d2 * 0.999, Z, l_max, dt_min, g=G) == 2
    assert steps_to_capture(d2 * 1.001, Z, l_max, dt_min, g=G) == 3
    d_inf = capturability_bound(math.inf, Z, l_max, dt_min, G)
    assert steps_to_capture(d_inf * 1.01, Z, l_max, dt_min, g=G) == math.inf


def test_a_com_below_the_ground_gives_nan_without_a_warning():
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        omega = natural_frequency(np.array([0.25, -0.01]), G)
        assert np.isfinite(omega[0]) and np.isnan(omega[1])
        assert np.isnan(capture_point(0.0, -0.01, 0.5, G))
