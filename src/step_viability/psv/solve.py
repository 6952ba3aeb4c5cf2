"""Solve the PSV problem for one initial state, with restarts, and turn it into a label.

Labelling rule (also in ``docs/psv.md``):

* **stable** — an attempt converges (IPOPT ``Solve_Succeeded`` or
  ``Solved_To_Acceptable_Level``) with margin m = |d_cp(S3)| − |d_cp(S2)| < 0 and a fall
  slack σ ≤ violation_tolerance: a dynamically feasible two-step plan exists that keeps every
  posture, contact and touchdown limit (CoM above min_com_height, trunk range, unilateral
  contact, ...) and brings the capture point closer to the stance foot. The
  NLP asks for m ≤ −margin_tolerance when it can (elastic constraint), so stable plans are
  not decided by round-off.
* **unstable** — an attempt converges but its plan has m ≥ 0 or needs σ > 0 to break a
  posture, contact or touchdown limit (the robot falls); or every attempt ended with IPOPT's
  ``Infeasible_Problem_Detected`` (no admissible step at all; margin NaN). A converged
  unstable attempt ends the search unless ``restart_when_unstable`` is set, in which case
  the remaining guesses also look for a viable plan and the best attempt is kept.
* **failed** — no attempt converged and infeasibility was not proven for all of them
  (iteration limit, restoration failure, ...). A failure is an outcome, not a label.

Attempts are tried in a fixed order of deterministic initial guesses (see
``initial_guesses``, one per ``initial_guess_durations``) until one converges or all were
used, so the same state gives the same outcome in any process (for a fixed backend).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from step_viability.psv.problem import PSVProblem, cp_offset
from step_viability.robot.impact import relabel
from step_viability.robot.model import N_Q, N_U

CONVERGED = ("Solve_Succeeded", "Solved_To_Acceptable_Level")
INFEASIBLE = "Infeasible_Problem_Detected"


@dataclass(frozen=True)
class PSVOutcome:
    """Everything recorded for one condition, whatever the result."""

    status: str
    margin: float
    d_cp_S2: float
    d_cp_S3: float
    violation: float
    cost: float
    T1: float
    T2: float
    solver_status: str
    iterations: int
    attempts: int
    wall_time_s: float
    solution: dict[str, np.ndarray] | None = field(default=None, repr=False)

    @property
    def label(self) -> int | None:
        """1 = stable (positive class), 0 = unstable, None when failed."""
        return {"stable": 1, "unstable": 0}.get(self.status)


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


def initial_guesses(problem: PSVProblem, s1: np.ndarray) -> list[np.ndarray]:
    """Deterministic starting points, one per ``initial_guess_durations`` T: each step moves
    the posture from S1's posture to its mirror image (legs swapped, a valid touchdown posture
    with S1's step length) along a cubic Hermite path, leaving step 1 with S1's velocities and
    arriving at the mean velocity (mirror − S1)/T; torques, accelerations, impulses and slacks
    start at zero."""
    settings = problem.settings
    n = settings.intervals_per_step
    q_start = np.asarray(s1[:N_Q], dtype=float)
    q_end = relabel(q_start)
    v_limit = settings.max_angular_velocity
    guesses = []
    for duration in settings.initial_guess_durations:
        mean_velocity = (q_end - q_start) / duration
        steps = {
            1: _hermite_path(q_start, np.asarray(s1[N_Q:], dtype=float), q_end, mean_velocity,
                             duration, n),
            2: _hermite_path(q_start, mean_velocity, q_end, mean_velocity, duration, n),
        }
        values = {"margin_slack": np.array([0.0]), "violation": np.array([0.0])}
        for k, (path, velocity) in steps.items():
            values |= {
                f"T{k}": np.array([duration]),
                f"q{k}": np.clip(path, -np.pi, np.pi),
                f"dq{k}": np.clip(velocity, -v_limit, v_limit),
                f"ddq{k}": np.zeros((N_Q, n + 1)),
                f"u{k}": np.zeros((N_U, n + 1)),
                f"ddq_mid{k}": np.zeros((N_Q, n)),
                f"u_mid{k}": np.zeros((N_U, n)),
                f"dqe_plus{k}": np.concatenate([relabel(mean_velocity), [0.0, 0.0]]),
                f"impulse{k}": np.zeros(2),
            }
        guesses.append(problem.pack(values))
    return guesses


def _cp_distance(problem: PSVProblem, q: np.ndarray, dq: np.ndarray) -> float:
    return abs(float(cp_offset(problem.model, q, dq)))


def post_impact_states(problem: PSVProblem,
                       sol: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """S2 and S3 (each 10 values q, q̇ after impact and relabelling) of a solution."""
    states = []
    for k in (1, 2):
        q_minus = sol[f"q{k}"][:, -1]
        states.append(np.concatenate([relabel(q_minus), relabel(sol[f"dqe_plus{k}"][:N_Q])]))
    return states[0], states[1]


def solve_psv(problem: PSVProblem, s1: np.ndarray) -> PSVOutcome:
    """Label the post-impact state S1 = (q1..q5, q̇1..q̇5) with the PSV criterion."""
    s1 = np.asarray(s1, dtype=float)
    start = time.perf_counter()
    iterations = 0
    statuses: list[str] = []
    best: tuple | None = None
    for w0 in initial_guesses(problem, s1):
        result = problem.solver(x0=w0, p=s1, lbx=problem.lbw, ubx=problem.ubw,
                                lbg=problem.lbg, ubg=problem.ubg)
        stats = problem.solver.stats()
        iterations += int(stats.get("iter_count", 0))
        statuses.append(stats["return_status"])
        if stats["return_status"] not in CONVERGED:
            continue
        sol = problem.unpack(np.asarray(result["x"]).ravel())
        s2, s3 = post_impact_states(problem, sol)
        reference = s2 if problem.settings.margin_reference == "S2" else s1
        d2 = _cp_distance(problem, reference[:N_Q], reference[N_Q:])
        d3 = _cp_distance(problem, s3[:N_Q], s3[N_Q:])
        margin = d3 - d2
        settings = problem.settings
        violation = float(sol["violation"][0])
        cost = (float(result["f"]) - settings.margin_penalty * float(sol["margin_slack"][0])
                - settings.violation_penalty * violation)
        viable = margin < 0 and violation <= settings.violation_tolerance
        rank = (not viable, violation, margin)
        if best is None or rank < best[0]:
            best = (rank, sol, margin, d2, d3, cost, stats["return_status"], violation)
        if viable or not settings.restart_when_unstable:
            break
    elapsed = time.perf_counter() - start
    if best is not None:
        rank, sol, margin, d2, d3, cost, solver_status, violation = best
        return PSVOutcome(
            status="unstable" if rank[0] else "stable", margin=margin, d_cp_S2=d2, d_cp_S3=d3,
            violation=violation,
            cost=cost, T1=float(sol["T1"][0]), T2=float(sol["T2"][0]),
            solver_status=solver_status, iterations=iterations, attempts=len(statuses),
            wall_time_s=elapsed, solution=sol,
        )
    proven_infeasible = all(status == INFEASIBLE for status in statuses)
    nan = float("nan")
    return PSVOutcome(
        status="unstable" if proven_infeasible else "failed", margin=nan, d_cp_S2=nan,
        d_cp_S3=nan, violation=nan, cost=nan, T1=nan, T2=nan, solver_status=statuses[-1],
        iterations=iterations, attempts=len(statuses), wall_time_s=elapsed,
    )
