"""Search for a PSV certificate for one initial state and turn the search into a label.

Labelling rule (also in ``docs/psv.md``):

* **stable** — the search found a *certificate*: a plan of the two-step NLP that

  1. meets every constraint and bound with both slacks set to zero, within
     ``constraint_tolerance + violation_tolerance`` in the slack's units (m, rad, m·g for
     forces, m·1 m/s for impulses; N·m for the dynamics residuals),
  2. has the capture-point margin m = |d_cp(S3)| − |d_cp(S_ref)| < 0 (exact |·|), and
  3. re-simulates: its planned torques drive the full dynamics from S1 (open loop, RK4) to
     within ``max_resimulation_error`` rad of the planned angles over step 1.

  Each check is recomputed from the stored plan by :func:`check_plan`, independently of
  IPOPT's own report; the figures (margin, slacks, constraint violation, re-simulation
  error, durations, cost, which attempt found it) are part of the outcome.
* **unstable** — no certificate after the whole search: every start of
  ``initial_guess_fractions`` was tried (an unresolved plan followed through the finer
  meshes of ``refinement_intervals`` first), no plan is unresolved, and at least one
  converged to a plan that needs the fall slack or has margin ≥ 0 (the robot falls, or
  steps on without bringing the capture point closer; the plan may be the elastic
  restart's), or all of them ended with IPOPT's ``Infeasible_Problem_Detected``.
  "Unstable" is only as good as this search: ``benchmarks/label_audit.py`` measures how
  often a much stronger one finds a certificate anyway.
* **failed** — no conclusion: no start converged (the elastic restart included, see
  below) and infeasibility was not proven for all of them, or the best plan is slack-free
  with a negative margin but fails the re-simulation check on every mesh it was solved on. A
  failure is an outcome, not a label.

When no start converged and not all of them proved infeasibility, the search tries one more
start if ``elastic_restart``: the first start with its slacks raised to the least values that
satisfy every row they relax (:func:`elastic_guess`), so IPOPT starts inside the elastic
problem's inequalities. The search stops at the first certificate. A state S1 that itself
violates a bound no slack relaxes (a joint speed above ``max_angular_velocity``) is unstable
without a search: the NLP has no feasible point.

With a warm-start library (``library.py``, ``psv.warm_start_library``), the first start is
the certified plan of the library state nearest to S1 instead of the first Hermite start;
with ``psv.outside_start_library``, a state whose trunk starts outside ``trunk_range``
starts from the nearest min-slack plan of the library's states outside the range instead.
With ``psv.warm_start_max_iter``, IPOPT stops that start at this many iterations instead of
``max_iter`` (a start that converges at all does so well before; docs/psv.md). The other
starts, the elastic restart (from that first start) and the rule are unchanged.

Starts are deterministic (the library is a fixed file), so the same state gives the same
outcome in any process and with either backend (the same NLP functions, compiled to C or
not, computing the same floating-point operations with the default C flags: see
``backend.py``). When the search from a library start would end failed, the cold first start
it replaced follows as a last attempt (with its elastic restart).
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any

import numpy as np

from step_viability.psv.library import WarmStarts, warm_starts_of
from step_viability.psv.params import (
    TRUNK_ANGLE,
    PSVParams,
    cold_search,
    outside_trunk_range,
)
from step_viability.psv.problem import PSVProblem
from step_viability.psv.trajectory import interpolate_step, resimulate_step
from step_viability.psv.transcription import ANGLE_BOUND, cp_offset
from step_viability.robot.impact import relabel
from step_viability.robot.model import N_Q, N_U

CONVERGED = ("Solve_Succeeded", "Solved_To_Acceptable_Level")
INFEASIBLE = "Infeasible_Problem_Detected"
SLACKS = ("violation", "margin_slack")


@dataclass(frozen=True)
class PlanCheck:
    """The certificate figures of one plan, recomputed from the plan itself.

    ``constraint_violation`` is the largest violation of a constraint row or a variable
    bound with both slacks at zero, each row divided by its fall-slack coefficient (so in
    m, rad, m·g or m·1 m/s; plain units for rows the slack does not relax). The margin row
    is left out: the exact margin is checked instead. ``resimulation_error`` is NaN when the
    plan was not re-simulated (it failed an earlier check)."""

    margin: float
    d_cp_S2: float
    d_cp_S3: float
    violation: float
    constraint_violation: float
    resimulation_error: float
    cost: float
    T1: float
    T2: float

    def is_certificate(self, settings: PSVParams) -> bool:
        """All three checks of the labelling rule pass."""
        return (self.slack_free(settings) and self.margin < 0
                and self.resimulation_error <= settings.max_resimulation_error)

    def slack_free(self, settings: PSVParams) -> bool:
        return self.constraint_violation <= (settings.constraint_tolerance
                                             + settings.violation_tolerance)


NO_PLAN = PlanCheck(*(float("nan"),) * len(fields(PlanCheck)))


@dataclass(frozen=True)
class PSVOutcome:
    """Everything recorded for one condition, whatever the result.

    ``plan`` holds the figures of the certificate for a stable outcome (``certificate_attempt``
    is the 1-based attempt that found it), otherwise those of the best converged attempt
    (``_rank``), or ``NO_PLAN`` (NaN) when none converged."""

    status: str
    reason: str
    plan: PlanCheck
    solver_status: str
    iterations: int
    attempts: int
    certificate_attempt: int | None
    wall_time_s: float
    solution: dict[str, np.ndarray] | None = field(default=None, repr=False)

    @property
    def label(self) -> int | None:
        """1 = stable (positive class), 0 = unstable, None when failed."""
        return {"stable": 1, "unstable": 0}.get(self.status)

    def record(self) -> dict[str, Any]:
        """The outcome as one flat mapping (the plan's figures beside the search's), as the
        label rows, the command line and the benchmarks store it."""
        return {"status": self.status, "reason": self.reason, **asdict(self.plan),
                "solver_status": self.solver_status, "iterations": self.iterations,
                "attempts": self.attempts, "certificate_attempt": self.certificate_attempt,
                "wall_time_s": self.wall_time_s}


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


def first_start_count(settings: PSVParams, s1: np.ndarray, n_starts: int) -> int:
    """How many of ``n_starts`` default starts the search tries before it widens: all, or
    ``starts_outside_trunk_range`` when S1's trunk angle is outside ``trunk_range``."""
    narrowed = settings.starts_outside_trunk_range
    if narrowed is None or not outside_trunk_range(s1[TRUNK_ANGLE], settings.trunk_range):
        return n_starts
    return min(narrowed, n_starts)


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


def _without_slacks(problem: PSVProblem, w: np.ndarray, **slacks: float) -> np.ndarray:
    values = problem.unpack(w) | {name: np.array([slacks.get(name, 0.0)]) for name in SLACKS}
    return problem.pack(values)


@dataclass(frozen=True)
class _SlackRows:
    """The constraint rows g of a plan with both slacks at zero (``plain``), how much each
    row moves per unit of fall slack (``per_fall``), and which row is the margin row."""

    plain: np.ndarray
    per_fall: np.ndarray
    margin_row: np.ndarray


def _slack_rows(problem: PSVProblem, s1: np.ndarray, w: np.ndarray) -> _SlackRows:
    g_of = problem.solver.get_function("nlp_g")

    def rows(w_: np.ndarray) -> np.ndarray:
        return np.asarray(g_of(w_, s1)).ravel()

    plain = rows(_without_slacks(problem, w))
    per_fall = rows(_without_slacks(problem, w, violation=1.0)) - plain
    # the margin row is g = m + tol − s_m: the only row that moves by −1 with s_m
    margin_row = np.abs(rows(_without_slacks(problem, w, margin_slack=1.0)) - plain + 1) < 1e-9
    return _SlackRows(plain, per_fall, margin_row)


def constraint_violation(problem: PSVProblem, s1: np.ndarray, w: np.ndarray) -> float:
    """Largest violation of a constraint row or variable bound of the plan ``w`` with both
    slacks at zero (see :class:`PlanCheck`), the margin row excluded."""
    r = _slack_rows(problem, s1, w)
    excess = np.maximum(problem.lbg - r.plain, r.plain - problem.ubg) / np.maximum(r.per_fall, 1.0)
    free = _without_slacks(problem, w)
    bounds = np.maximum(problem.lbw - free, free - problem.ubw)
    everything = np.concatenate([np.where(r.margin_row, 0.0, excess), bounds, [0.0]])
    return float(np.max(np.nan_to_num(everything, nan=np.inf)))  # a NaN row is violated


def elastic_guess(problem: PSVProblem, s1: np.ndarray, w: np.ndarray) -> np.ndarray:
    """The start ``w`` with its slacks raised to the least values that satisfy every row they
    relax. Each relaxed row is affine in the fall slack, g(σ) = g₀ + c·σ (c = ±1, m or m·g,
    :class:`PlanCheck`), so row by row σ ≥ (lbg − g₀)/c for c > 0 and σ ≥ (ubg − g₀)/c for
    c < 0; σ is the largest of these and 0, s_m the margin row's excess (g = m + tol − s_m ≤
    0) and 0. IPOPT then starts inside the elastic problem's inequalities instead of far
    outside them (the restart of a search in which no start converged, e.g. a state whose
    trunk is far outside ``trunk_range``)."""
    r = _slack_rows(problem, s1, w)
    c = r.per_fall
    relaxed = (c != 0) & ~r.margin_row & np.isfinite(r.plain)
    bound = np.where(c > 0, problem.lbg, problem.ubg)
    with np.errstate(invalid="ignore"):
        needed = (bound - r.plain)[relaxed] / c[relaxed]
    sigma = np.max(needed[np.isfinite(needed)], initial=0.0)
    margin_excess = (r.plain - problem.ubg)[r.margin_row]
    values = problem.unpack(w) | {"violation": np.array([sigma]),
                                  "margin_slack": np.array([np.max(margin_excess, initial=0.0)])}
    return problem.pack(values)


def bound_violated_by_s1(settings: PSVParams, s1: np.ndarray) -> str | None:
    """Which variable bound S1 itself violates, if any: the first node is S1, and no slack
    relaxes the bounds |q| ≤ π, |q̇| ≤ ``max_angular_velocity``, so the NLP then has no
    feasible point at all (a proof, not a search result)."""
    q, dq = np.abs(s1[:N_Q]), np.abs(s1[N_Q:])
    if not np.all(q <= ANGLE_BOUND):
        return f"S1 violates the joint angle bound of {ANGLE_BOUND:.4g} rad"
    if not np.all(dq <= settings.max_angular_velocity):
        return f"S1 violates the joint speed bound of {settings.max_angular_velocity:g} rad/s"
    return None


def check_plan(problem: PSVProblem, s1: np.ndarray, w: np.ndarray,
               objective: float | None = None) -> PlanCheck:
    """The certificate figures of the plan ``w`` for S1, computed from the plan alone.

    The re-simulation (the costly check) runs only when the plan is slack-free with a
    negative margin. ``objective`` (IPOPT's f) gives the cost without the penalties."""
    settings = problem.settings
    sol = problem.unpack(w)
    s2, s3 = post_impact_states(problem, sol)
    reference = s2 if settings.margin_reference == "S2" else s1
    d2 = _cp_distance(problem, reference[:N_Q], reference[N_Q:])
    d3 = _cp_distance(problem, s3[:N_Q], s3[N_Q:])
    violation = float(sol["violation"][0])
    cost = float("nan") if objective is None else (
        objective - settings.margin_penalty * float(sol["margin_slack"][0])
        - settings.violation_penalty * violation)
    check = PlanCheck(margin=d3 - d2, d_cp_S2=d2, d_cp_S3=d3, violation=violation,
                      constraint_violation=constraint_violation(problem, s1, w),
                      resimulation_error=float("nan"), cost=cost, T1=float(sol["T1"][0]),
                      T2=float(sol["T2"][0]))
    if check.slack_free(settings) and check.margin < 0:
        check = replace(check, resimulation_error=resimulate_step(problem.model, sol))
    return check


def _rank(check: PlanCheck, settings: PSVParams) -> tuple:
    """Order of converged attempts: certificates, then unresolved plans (slack-free with a
    negative margin), then slack-free plans by margin, then the rest by slack."""
    slack_free = check.slack_free(settings)
    return (not check.is_certificate(settings), not _unresolved(check, settings),
            not slack_free, check.margin if slack_free else check.constraint_violation)


@dataclass(frozen=True)
class _Attempt:
    solver_status: str
    iterations: int
    check: PlanCheck | None = None
    w: np.ndarray | None = None


def _attempt(problem: PSVProblem, s1: np.ndarray, w0: np.ndarray) -> _Attempt:
    result = problem.solver(x0=w0, p=s1, lbx=problem.lbw, ubx=problem.ubw, lbg=problem.lbg,
                            ubg=problem.ubg)
    stats = problem.solver.stats()
    status, iterations = stats["return_status"], int(stats.get("iter_count", 0))
    if status not in CONVERGED:
        return _Attempt(status, iterations)
    w = np.asarray(result["x"]).ravel()
    return _Attempt(status, iterations, check_plan(problem, s1, w, float(result["f"])), w)


def _unresolved(check: PlanCheck, settings: PSVParams) -> bool:
    """A slack-free plan with a negative margin that fails the re-simulation: the mesh does
    not resolve it, so the next step of the search is a finer mesh, not another start."""
    return (check.slack_free(settings) and check.margin < 0
            and not check.is_certificate(settings))


def _refine(attempt: _Attempt, solved_on: PSVProblem, s1: np.ndarray,
            refined: Sequence[PSVProblem],
            attempts: list[_Attempt]) -> tuple[_Attempt, PSVProblem]:
    """Follow an unresolved plan through the finer meshes: resample it onto the next mesh and
    solve there, until its plan is a certificate, is no longer unresolved (it needs the
    slack or has margin ≥ 0: resolved the other way), or the finest mesh is reached. Returns
    the last converged attempt and its problem (the input when no refinement converged)."""
    for fine in refined:
        if not _unresolved(attempt.check, solved_on.settings):
            break
        next_attempt = _attempt(fine, s1, resampled_guess(fine, solved_on.unpack(attempt.w)))
        attempts.append(next_attempt)
        if next_attempt.check is None:
            break
        attempt, solved_on = next_attempt, fine
    return attempt, solved_on


def solve_psv(problem: PSVProblem, s1: np.ndarray, guesses: Sequence[np.ndarray] | None = None,
              refined: Sequence[PSVProblem] = (), library: WarmStarts | None = None,
              warm: PSVProblem | None = None) -> PSVOutcome:
    """Label the post-impact state S1 = (q1..q5, q̇1..q̇5) with the PSV criterion.

    The starts ``guesses`` (default :func:`initial_guesses`, whose first start is replaced
    by the library's plan for S1 when a ``library`` is given and has one: the nearest
    certified plan, or the nearest min-slack plan for a state outside ``trunk_range``; see
    ``library.py``) are tried in order until one gives a certificate; if none converged (and
    not all proved infeasibility), the elastic restart from the first start follows
    (``elastic_restart``). A start whose plan is
    slack-free with a negative margin but fails the re-simulation (a plan the mesh does not
    resolve) is followed through the finer meshes of ``refined`` (:func:`_refine`) before
    the next start; the refined plan then stands for it. The outcome is that of the best
    plan of all attempts (``_rank``); a state outside the variable bounds is unstable
    without a search (:func:`bound_violated_by_s1`).

    A state whose trunk starts outside ``trunk_range`` tries only the first
    ``starts_outside_trunk_range`` default starts (:func:`first_start_count`; and the
    elastic restart); when they reach no conclusion (the outcome would be failed), the
    remaining starts follow, so such a search ends failed exactly when the whole one would.
    The reason says which. Explicit ``guesses`` are never narrowed.

    When the search with a ``library`` would end without a conclusion (failed), the cold
    first start that the library's plan replaced is tried last, and its elastic restart if
    it does not converge either; after a min-slack start, the nearest certified plan (and
    its elastic restart) comes before it. The reason says which followed. Every other
    outcome is the one of the search without these fallbacks. ``warm`` (the same NLP with
    another iteration limit: ``warm_start_max_iter``, see :func:`label_state`) solves the
    library's start when it is a certified plan, and nothing else: its refinements, the
    elastic restarts, the other starts and a min-slack start keep ``problem``'s."""
    s1 = np.asarray(s1, dtype=float)
    settings = problem.settings
    starts = list(guesses) if guesses is not None else initial_guesses(problem, s1)
    library_start = (library.start_for(s1, settings.trunk_range)
                     if guesses is None and library is not None else None)
    fallbacks: list[tuple[str, np.ndarray]] = []  # tried in order if the outcome would fail
    first_on = problem
    if library_start is not None:
        if not library.min_slack_for(s1, settings.trunk_range):
            first_on = warm or problem
        elif library.certified is not None:
            fallbacks.append(("the nearest certified plan", library.certified.start_for(s1)))
        fallbacks.append(("the cold first start", starts[0]))
        starts[0] = library_start
    if not starts:
        raise ValueError("solve_psv needs at least one start")
    start = time.perf_counter()
    outside = bound_violated_by_s1(settings, s1)
    if outside is not None:
        return PSVOutcome(status="unstable", reason=outside, plan=NO_PLAN, solver_status="",
                          iterations=0, attempts=0, certificate_attempt=None,
                          wall_time_s=time.perf_counter() - start)
    attempts: list[_Attempt] = []
    best: tuple | None = None

    def run(w0: np.ndarray, on: PSVProblem = problem) -> bool:
        """One start solved on ``on`` (and its refinement); True when it gave a
        certificate."""
        nonlocal best
        attempt = _attempt(on, s1, w0)
        attempts.append(attempt)
        if attempt.check is None:
            return False
        attempt, solved_on = _refine(attempt, on, s1, refined, attempts)
        rank = _rank(attempt.check, solved_on.settings)
        if best is None or rank < best[0]:
            best = (rank, attempt, solved_on, len(attempts))
        return attempt.check.is_certificate(solved_on.settings)

    def undecided() -> bool:
        """No conclusion yet: nothing converged and not all proved infeasibility, or the best
        plan is unresolved (the outcome would be failed)."""
        if best is None:
            return not all(a.solver_status == INFEASIBLE for a in attempts)
        return _unresolved(best[1].check, best[2].settings)

    n_first = len(starts) if guesses is not None else first_start_count(settings, s1,
                                                                          len(starts))
    certified = any(run(w0, first_on if i == 0 else problem)  # any() stops at the first
                    for i, w0 in enumerate(starts[:n_first]))
    # no start converged (so none gave a certificate), and not all proved infeasibility
    if best is None and settings.elastic_restart and undecided():
        run(elastic_guess(problem, s1, starts[0]))
    narrowed = ""
    if n_first < len(starts) and not certified:
        if undecided():  # widen: the remaining starts, as the whole search would try them
            any(run(w0) for w0 in starts[n_first:])
            narrowed = (f" (all {len(starts)} starts: S1's trunk is outside trunk_range and "
                        f"the first {n_first} reached no conclusion)")
        else:
            narrowed = (f" ({n_first} of {len(starts)} starts: S1's trunk is outside "
                        "trunk_range)")
    followed = []
    for name, w0 in fallbacks:
        if not undecided():  # the outcome would no longer be failed
            break
        run(w0)
        if best is None and settings.elastic_restart and undecided():
            run(elastic_guess(problem, s1, w0))
            name += " and its elastic restart"
        followed.append(name)
    if followed:
        narrowed += (" (no conclusion from the library's start: "
                     f"{', then '.join(followed)} followed)")
    elapsed = time.perf_counter() - start
    common = {"iterations": sum(a.iterations for a in attempts), "attempts": len(attempts),
              "wall_time_s": elapsed}
    if best is None:
        statuses = [a.solver_status for a in attempts]
        proven_infeasible = all(status == INFEASIBLE for status in statuses)
        return PSVOutcome(
            status="unstable" if proven_infeasible else "failed",
            reason=("every start proven infeasible" if proven_infeasible
                    else "no start converged") + narrowed,
            plan=NO_PLAN, solver_status=statuses[-1], certificate_attempt=None, **common)
    _, attempt, solved_on, number = best
    check = attempt.check
    intervals = solved_on.settings.intervals_per_step
    mesh = "" if intervals == settings.intervals_per_step else (
        f" on the refined mesh of {intervals} intervals")
    mesh += narrowed
    if check.is_certificate(solved_on.settings):
        status, reason = "stable", "certificate" + mesh
    elif _unresolved(check, solved_on.settings):
        status, reason = "failed", "slack-free plan fails the re-simulation check" + mesh
    elif check.slack_free(settings):
        status, reason = "unstable", "no certificate: best plan has margin >= 0" + mesh
    else:
        status, reason = "unstable", "no certificate: best plan needs the fall slack" + mesh
    return PSVOutcome(
        status=status, reason=reason, plan=check, solver_status=attempt.solver_status,
        certificate_attempt=number if status == "stable" else None,
        solution=solved_on.unpack(attempt.w), **common)


def refined_settings(settings: PSVParams) -> list[PSVParams]:
    """The settings of each refinement mesh (``refinement_intervals``), coarse to fine."""
    return [settings.model_copy(update={"intervals_per_step": n, "refinement_intervals": ()})
            for n in settings.refinement_intervals]


def label_state(settings: PSVParams, s1: np.ndarray, backend: str | None = None,
                library: WarmStarts | None = None) -> PSVOutcome:
    """:func:`solve_psv` on the process's cached problems of ``settings`` (and of its
    refinement meshes), with the warm starts of ``library`` if any, the library's start
    solved with IPOPT's limit at ``warm_start_max_iter`` when that is set: how the pipeline,
    the command line and the benchmarks label a state."""
    from step_viability.psv.backend import cached_problem

    limit = settings.warm_start_max_iter
    warm = (cached_problem(settings.model_copy(update={"max_iter": limit}), backend)
            if library is not None and limit is not None and limit != settings.max_iter
            else None)
    return solve_psv(cached_problem(settings, backend), s1,
                     refined=[cached_problem(fine, backend) for fine in refined_settings(settings)],
                     library=library, warm=warm)


# --- the warm-start library's states (library.py): plans of the cold search --------------

def library_plan(settings: PSVParams, s1: np.ndarray,
                 backend: str | None = None) -> tuple[PSVOutcome, np.ndarray | None]:
    """The cold-search outcome of S1 (:func:`label_state` without a library) and the plan a
    library keeps of it, as a decision vector of the default problem: a certificate on the
    default mesh, or, for a state whose trunk starts outside ``trunk_range``, an unstable
    outcome's plan on the default mesh (its min-slack plan); else None."""
    from step_viability.psv.backend import cached_problem

    outcome = label_state(settings, s1, backend)
    on_default_mesh = (outcome.solution is not None and
                       outcome.solution["q1"].shape[1] == settings.intervals_per_step + 1)
    kept = outcome.status == "stable" or (
        outcome.status == "unstable"
        and outside_trunk_range(float(s1[TRUNK_ANGLE]), settings.trunk_range))
    if not (on_default_mesh and kept):
        return outcome, None
    return outcome, cached_problem(settings, backend).pack(outcome.solution)


def build_library(settings: PSVParams, states: np.ndarray,
                  backend: str | None = None) -> WarmStarts | None:
    """The warm starts (``library.py``) of the search of ``settings`` from the library
    ``states`` labelled in this process with the cold search (:func:`library_plan`); the
    pipeline's library stage does the same on Dask."""
    cold = cold_search(settings)
    labelled = [library_plan(cold, s1, backend) for s1 in np.asarray(states, dtype=float)]
    return warm_starts_of(settings, states, [outcome.status for outcome, _ in labelled],
                          [plan for _, plan in labelled])
