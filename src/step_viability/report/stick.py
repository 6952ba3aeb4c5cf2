"""Stick figures of the five-link biped (matplotlib, no I/O: callers save the figure)."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.axes import Axes  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from matplotlib.patches import Arc  # noqa: E402

from step_viability.robot.model import N_Q, RobotModel  # noqa: E402

STANCE_COLOR = "tab:blue"
SWING_COLOR = "tab:red"
TRUNK_COLOR = "0.25"


def joint_positions(model: RobotModel, q: np.ndarray,
                    origin: np.ndarray | None = None) -> np.ndarray:
    """2×6 joint positions (stance foot, stance knee, hip, top, swing knee, swing foot)."""
    pts = np.asarray(model.points(np.asarray(q, dtype=float)))
    return pts if origin is None else pts + np.asarray(origin, dtype=float)[:, None]


def draw_posture(ax: Axes, model: RobotModel, q: np.ndarray, origin: np.ndarray | None = None,
                 alpha: float = 1.0, linewidth: float = 3.0) -> np.ndarray:
    """Draw one posture; returns its joint positions."""
    p = joint_positions(model, q, origin)
    foot_st, knee_st, hip, top, knee_sw, foot_sw = p.T
    for a, b, color in ((foot_st, knee_st, STANCE_COLOR), (knee_st, hip, STANCE_COLOR),
                        (hip, top, TRUNK_COLOR), (hip, knee_sw, SWING_COLOR),
                        (knee_sw, foot_sw, SWING_COLOR)):
        ax.plot([a[0], b[0]], [a[1], b[1]], color=color, lw=linewidth, alpha=alpha,
                solid_capstyle="round")
    ax.plot(p[0, :3], p[1, :3], "o", color="k", ms=3, alpha=alpha)
    return p


def sign_convention_figure(model: RobotModel) -> Figure:
    """The project's sign convention: absolute angles from the upward vertical, counter-clockwise
    positive, every leg link oriented foot → hip, x forward."""
    q = np.array([0.35, 0.1, -0.3, -0.15, 0.0])
    hip_height = model.params.l[0] * np.cos(q[0]) + model.params.l[1] * np.cos(q[1])
    q[4] = -np.arccos((hip_height - model.params.l[3] * np.cos(q[3])) / model.params.l[4])
    fig, ax = plt.subplots(figsize=(6.4, 6.0))
    p = draw_posture(ax, model, q)
    labels = ["Q1 (stance tibia)", "Q2 (stance femur)", "Q3 (trunk)", "Q4 (swing femur)",
              "Q5 (swing tibia)"]
    # each angle is drawn at the link's foot-side end (the trunk at the hip)
    bases = [p[:, 0], p[:, 1], p[:, 2], p[:, 4], p[:, 5]]
    offsets = [(0.07, 0.02), (0.08, 0.0), (0.07, 0.0), (-0.2, 0.03), (-0.2, 0.04)]
    for i in range(N_Q):
        base = bases[i]
        angle_deg = np.degrees(q[i])
        ax.plot([base[0], base[0]], [base[1], base[1] + 0.07], ":", color="0.5", lw=1)
        theta1, theta2 = sorted((90.0, 90.0 + angle_deg))
        ax.add_patch(Arc(base, 0.09, 0.09, theta1=theta1, theta2=theta2, color="k", lw=1))
        mid = np.radians(90.0 + angle_deg / 2)
        arc_point = base + 0.045 * np.array([np.cos(mid), np.sin(mid)])
        ax.annotate(f"{labels[i]}\n{q[i]:+.2f} rad", xy=arc_point,
                    xytext=base + np.array(offsets[i]), fontsize=7,
                    arrowprops={"arrowstyle": "-", "color": "0.6", "lw": 0.6})
    ax.annotate("", xy=(0.12, -0.03), xytext=(-0.02, -0.03),
                arrowprops={"arrowstyle": "->", "lw": 1.2})
    ax.text(0.05, -0.055, "x: walking direction", ha="center", fontsize=8)
    ax.annotate("", xy=(-0.3, 0.1), xytext=(-0.3, 0.0), arrowprops={"arrowstyle": "->", "lw": 1.2})
    ax.text(-0.29, 0.1, "y", fontsize=8)
    ax.axhline(0.0, color="0.3", lw=1)
    ax.set_aspect("equal")
    ax.set_xlim(-0.35, 0.35)
    ax.set_ylim(-0.08, 0.62)
    ax.set_title("Absolute link angles from the upward vertical, counter-clockwise positive;\n"
                 "legs oriented foot → knee → hip (stance: blue, swing: red)", fontsize=9)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    fig.tight_layout()
    return fig
