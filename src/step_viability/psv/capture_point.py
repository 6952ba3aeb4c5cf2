"""Instantaneous capture point and N-step capturability of a point-foot biped.

Linear inverted pendulum (Koolen et al., IJRR 31(9), 2012), with the CoM at height z:

    ω = √(g / z),      x_cp = x_com + ẋ_com / ω,      d_cp = |x_cp − x_foot|.

A point-foot state is N-step capturable when d_cp ≤ d_N with

    d_N = ℓ_max · b (1 − b^N) / (1 − b),      b = exp(−ω Δt_min),

ℓ_max the maximum step length and Δt_min the minimum step duration; d_0 = 0 and
d_∞ = ℓ_max / (exp(ω Δt_min) − 1). The functions work on floats, numpy arrays and CasADi
symbols alike. A CoM at or below the ground (z ≤ 0, which a converged plan that needs the
fall slack can reach) has no ω: numerically, ω and x_cp are then NaN (or inf), silently.
"""

from __future__ import annotations

import math
from typing import TypeVar

import casadi as ca
import numpy as np

Scalar = TypeVar("Scalar", float, np.ndarray, ca.SX, ca.MX)


def _sqrt(x):
    if isinstance(x, (ca.SX, ca.MX, ca.DM)):
        return ca.sqrt(x)
    with np.errstate(invalid="ignore"):  # z ≤ 0 (a plan through the floor): NaN, no warning
        return np.sqrt(x)


def _exp(x):
    return ca.exp(x) if isinstance(x, (ca.SX, ca.MX, ca.DM)) else np.exp(x)


def natural_frequency(com_height: Scalar, g: float = 9.81) -> Scalar:
    """ω = √(g / z) of the linear inverted pendulum [1/s]."""
    return _sqrt(g / com_height)


def capture_point(com_x: Scalar, com_height: Scalar, com_vx: Scalar, g: float = 9.81) -> Scalar:
    """x_cp = x_com + ẋ_com / ω with ω = √(g / z_com)."""
    return com_x + com_vx / natural_frequency(com_height, g)


def capture_point_offset(
    com_x: Scalar, com_height: Scalar, com_vx: Scalar, foot_x: Scalar = 0.0, g: float = 9.81
) -> Scalar:
    """Signed x_cp − x_foot; positive when the capture point lies ahead of the foot."""
    return capture_point(com_x, com_height, com_vx, g) - foot_x


def capturability_bound(
    n_steps: int | float, com_height: Scalar, max_step_length: float, min_step_time: float,
    g: float = 9.81,
) -> Scalar:
    """d_N = ℓ_max·b(1 − b^N)/(1 − b), b = exp(−ω Δt_min); n_steps = inf gives d_∞."""
    b = _exp(-natural_frequency(com_height, g) * min_step_time)
    if n_steps == math.inf:
        return max_step_length * b / (1 - b)
    return max_step_length * b * (1 - b**n_steps) / (1 - b)


def steps_to_capture(
    cp_distance: float, com_height: float, max_step_length: float, min_step_time: float,
    max_steps: int = 50, g: float = 9.81,
) -> float:
    """Smallest N ≥ 0 with d_cp ≤ d_N; inf when the state is not capturable in ``max_steps``."""
    for n in range(max_steps + 1):
        if cp_distance <= capturability_bound(n, com_height, max_step_length, min_step_time, g):
            return float(n)
    return math.inf
