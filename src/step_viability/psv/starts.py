"""The starting points of the PSV search: deterministic Hermite paths spanning the duration
bounds, a plan resampled onto a finer mesh, and the elastic start of a search in which no
start converged."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from step_viability.psv.certificate import FALL_SLACKS, SLACKS, plain_rows
from step_viability.psv.params import PSVParams
from step_viability.psv.problem import PSVProblem
from step_viability.psv.trajectory import interpolate_step
from step_viability.robot.impact import relabel
from step_viability.robot.model import N_Q, N_U


def _hermite_path(q_start: np.ndarray, v_start: np.ndarray, q_end: np.ndarray, v_end: np.ndarray,
                  duration: float, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Cubic Hermite path through (q_start, v_start) at t = 0 and (q_end, v_end) at t = duration,
    sampled at n + 1 equally spaced nodes: positions and velocities, each (5, n + 1)."""
    s = np.linspace(0.0, 1.0, n + 1)[None, :]
    basis = (2 * s**3 - 3 * s**2 + 1, s**3 - 2 * s**2 + s, -2 * s**3 + 3 * s**2, s**3 - s**2)
    slopes = ((6 * s**2 - 6 * s) / duration, 3 * s**2 - 4 * s + 1, (6 * s - 6 * s**2) / duration,
              3 * s**2 - 2 * s)
    terms = (q_start[:, None], duration * v_start[:, None], q_end[:, None],
             duration * v_end[:, None])
    path = sum(b * t for b, t in zip(basis, terms, strict=True))
    velocity = sum(d * t for d, t in zip(slopes, (q_start[:, None], v_start[:, None],
                                                  q_end[:, None], v_end[:, None]), strict=True))
    return path, velocity


def start_durations(settings: PSVParams) -> list[tuple[float, float]]:
    """(T1, T2) of every start: T = T_min + f·(T_max − T_min) for each f of
    ``initial_guess_fractions``, the same for both steps."""
    lo, hi = settings.step_duration
    return [(lo + f * (hi - lo),) * 2 for f in settings.initial_guess_fractions]


def initial_guesses(problem: PSVProblem, s1: np.ndarray,
                    durations: Sequence[tuple[float, float]] | None = None) -> list[np.ndarray]:
    """Deterministic starting points, one per (T1, T2) of ``durations`` (default
    :func:`start_durations`): each step moves the posture from S1's posture to its mirror
    image (legs swapped, a valid touchdown posture with S1's step length) along a cubic
    Hermite path, leaving step 1 with S1's velocities and arriving at the mean velocity
    (mirror − S1)/T; torques, accelerations, impulses and slacks start at zero."""
    settings = problem.settings
    n = settings.intervals_per_step
    q_start = np.asarray(s1[:N_Q], dtype=float)
    q_end = relabel(q_start)
    v_limit = settings.max_angular_velocity
    guesses = []
    for t1, t2 in durations if durations is not None else start_durations(settings):
        v1, v2 = (q_end - q_start) / t1, (q_end - q_start) / t2
        steps = {
            1: (t1, *_hermite_path(q_start, np.asarray(s1[N_Q:], dtype=float), q_end, v1, t1, n),
                v1),
            2: (t2, *_hermite_path(q_start, v1, q_end, v2, t2, n), v2),
        }
        values = {name: np.array([0.0]) for name in SLACKS}
        for k, (duration, path, velocity, arrival) in steps.items():
            values |= {
                f"T{k}": np.array([duration]),
                f"q{k}": np.clip(path, -np.pi, np.pi),
                f"dq{k}": np.clip(velocity, -v_limit, v_limit),
                f"ddq{k}": np.zeros((N_Q, n + 1)),
                f"u{k}": np.zeros((N_U, n + 1)),
                f"ddq_mid{k}": np.zeros((N_Q, n)),
                f"u_mid{k}": np.zeros((N_U, n)),
                f"dqe_plus{k}": np.concatenate([relabel(arrival), [0.0, 0.0]]),
                f"impulse{k}": np.zeros(2),
            }
        guesses.append(problem.pack(values))
    return guesses


def resampled_guess(problem: PSVProblem, solution: dict[str, np.ndarray]) -> np.ndarray:
    """A plan of any mesh (e.g. a certificate at 12 intervals) as a starting point on the mesh
    of ``problem``: q, q̇, q̈ and u of each step at the new nodes and midpoints from the
    Hermite–Simpson interpolation of ``interpolate_step``; durations, post-impact velocities,
    impulses and slacks copied."""
    n = problem.settings.intervals_per_step
    values = {name: solution[name] for name in (*SLACKS, "T1", "T2", "dqe_plus1",
                                                  "dqe_plus2", "impulse1", "impulse2")}
    for k in (1, 2):
        nodes = np.linspace(0.0, float(solution[f"T{k}"][0]), n + 1)
        at_nodes = interpolate_step(solution, nodes, k)
        at_mids = interpolate_step(solution, (nodes[:-1] + nodes[1:]) / 2, k)
        values |= {f"q{k}": at_nodes["q"], f"dq{k}": at_nodes["dq"], f"ddq{k}": at_nodes["ddq"],
                   f"u{k}": at_nodes["u"], f"ddq_mid{k}": at_mids["ddq"],
                   f"u_mid{k}": at_mids["u"]}
    return problem.pack(values)


def elastic_guess(problem: PSVProblem, s1: np.ndarray, w: np.ndarray) -> np.ndarray:
    """The start ``w`` with its slacks raised to the least values that satisfy every row they
    relax. Each relaxed row of step k is affine in its slack, g(σ_k) = g₀ + c·σ_k (c = ±1, m
    or m·g, the transcription's ``row_fall_coefficient``), so row by row σ_k ≥ (lbg − g₀)/c
    for c > 0 and σ_k ≥ (ubg − g₀)/c for c < 0; σ_k is the largest of these and 0, s_m the
    margin row's excess (g = m + tol − s_m ≤ 0) and 0. IPOPT then starts inside the elastic
    problem's inequalities instead of far outside them (the restart of a search in which no
    start converged)."""
    plain = plain_rows(problem, s1, w)
    c = problem.row_fall_coefficient
    bound = np.where(c > 0, problem.lbg, problem.ubg)
    values = problem.unpack(w)
    for k, name in FALL_SLACKS.items():
        relaxed = (c != 0) & (problem.row_step == k) & np.isfinite(plain)
        with np.errstate(invalid="ignore"):
            needed = (bound - plain)[relaxed] / c[relaxed]
        values[name] = np.array([np.max(needed[np.isfinite(needed)], initial=0.0)])
    margin_excess = (plain - problem.ubg)[problem.margin_row]
    values["margin_slack"] = np.array([np.max(margin_excess, initial=0.0)])
    return problem.pack(values)
