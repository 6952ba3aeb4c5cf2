"""The three filters of section 2.3 that keep the grid near the stable/unstable border.

1. CoM height:  y_com(S1) > ratio · z_ref, with z_ref the average CoM height of healthy
   human gait scaled to the robot by leg length: z_ref = k_h · (l1 + l2), where k_h is the
   human CoM height over leg length (≈ 0.55 H / 0.53 H ≈ 1.04 from Winter's anthropometric
   proportions: CoM at about 55% of stature, hip joint at 53%; see docs/dataset.md).
2. CoM vertical velocity:  ẏ_com(S1) > v_min (paper: −0.6 m/s).
3. N-step capturability:  |x_cp(S1) − x_foot| ≤ d_N with N = max_capture_steps (paper: 3),
   the point-foot bound of Koolen et al. (``psv.capture_point``).
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from step_viability.psv.capture_point import capturability_bound, capture_point_offset
from step_viability.robot.model import N_Q, RobotModel


@dataclass(frozen=True)
class FilterSpec:
    """Thresholds of the three filters."""

    com_height_ratio: float = 0.74
    human_com_height_over_leg_length: float = 1.04
    min_com_vertical_velocity: float = -0.6
    max_capture_steps: int = 3
    max_step_length: float = 0.38
    min_step_time: float = 0.15


def com_states(model: RobotModel, states: np.ndarray) -> np.ndarray:
    """Whole-body CoM (x, y, vx, vy) of many states at once; shape (n, 4)."""
    if len(states) == 0:
        return np.zeros((0, 4))
    mapped = model.com.map(len(states))
    return np.asarray(mapped(ca.DM(states[:, :N_Q].T), ca.DM(states[:, N_Q:].T))).T


def filter_masks(model: RobotModel, states: np.ndarray, spec: FilterSpec) -> dict[str, np.ndarray]:
    """Boolean mask of each filter, in the order they are applied (each independent)."""
    com = com_states(model, states)
    z_ref = spec.human_com_height_over_leg_length * model.params.leg_length
    height = np.maximum(com[:, 1], 1e-9)
    cp = np.abs(capture_point_offset(com[:, 0], height, com[:, 2], 0.0, model.params.g))
    bound = capturability_bound(spec.max_capture_steps, height, spec.max_step_length,
                                spec.min_step_time, model.params.g)
    return {
        "com_height": com[:, 1] > spec.com_height_ratio * z_ref,
        "com_vertical_velocity": com[:, 3] > spec.min_com_vertical_velocity,
        "capturability": cp <= bound,
    }
