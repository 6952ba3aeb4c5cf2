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


PLANNED_STEP_CHANNELS = ("Q1", "Q2", "Q3", "Q4", "Q5", "CoM_x", "CoM_y", "PSW_x", "PSW_y",
                         "CP_x")


def planned_step_figure(model: RobotModel, steps: dict[str, dict[str, np.ndarray]],
                        n_snapshots: int = 4) -> Figure:
    """One panel per planned step (title → its 1 kHz channels ``PLANNED_STEP_CHANNELS``):
    postures at ``n_snapshots`` evenly spaced samples (fainter = earlier), the CoM and
    swing-foot paths, and the capture point ``CP_x`` on the ground at each snapshot (the
    last one filled), the stance foot at the origin."""
    fig = Figure(figsize=(5.0 * len(steps), 4.4))
    axes = fig.subplots(1, len(steps), squeeze=False)
    for ax, (title, channels) in zip(axes[0], steps.items(), strict=True):
        n = len(channels["Q1"])
        samples = np.unique(np.linspace(0, n - 1, n_snapshots).round().astype(int))
        for i, sample in enumerate(samples):
            alpha = 0.25 + 0.75 * (i + 1) / len(samples)
            q = np.array([channels[f"Q{j}"][sample] for j in range(1, N_Q + 1)])
            draw_posture(ax, model, q, alpha=alpha, linewidth=2.0)
            last = i == len(samples) - 1
            ax.plot(channels["CP_x"][sample], 0.0, "D", ms=6, color="tab:green", alpha=alpha,
                    mfc="tab:green" if last else "none",
                    label="capture point CP_x" if last else None)
        ax.plot(channels["CoM_x"], channels["CoM_y"], ":", color="k", lw=1, label="CoM path")
        ax.plot(channels["PSW_x"], channels["PSW_y"], "--", color=SWING_COLOR, lw=1,
                label="swing foot path")
        ax.axhline(0.0, color="0.3", lw=1)
        ax.set_aspect("equal")
        ax.set_title(f"{title}\n{n} samples at 1 kHz", fontsize=9)
        ax.set_xlabel("x [m] (stance foot at 0)")
        ax.set_ylabel("y [m]")
        ax.legend(fontsize=7, loc="upper left")
    fig.tight_layout()
    return fig
