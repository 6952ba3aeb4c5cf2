"""The PSV search: try the starts, refine unresolved plans, restart elastically, give every
unstable label its cause, and label.

The search stops at the first certificate (``certificate.py``); the outcome follows the rule
of ``outcome.py``. When no start converged and not all of them proved infeasibility, the
search tries one more start if ``elastic_restart``: the first start with its slacks raised to
the least values that satisfy every row they relax (``starts.elastic_guess``), so IPOPT
starts inside the elastic problem's inequalities. A state S1 that itself violates a bound no
slack relaxes (a joint speed above ``max_angular_velocity``) is unstable without a search: the
NLP has no feasible point (cause ``step1``).

**The cause of an unstable label, in two phases** (``psv.stored_step: psv_plan``). Each step
has its own fall slack (σ₁: the rows of step 1 and its impact; σ₂: step 2 and its impact).
A step 1 is *executable* when it keeps every row of step 1 and its impact with σ₁ = 0 and
re-simulates within ``max_resimulation_error``. When the search ends unstable:

1. if its best plan's step 1 is executable, that plan stands: its σ₂ is the least of the
   plans with that σ₁ (a weighted optimum), cause ``step2`` when step 2 needs its slack, else
   ``capture_point``;
2. otherwise *phase 1* minimises σ₁ over step 1 alone (the rows of step 2 and the margin
   row free, step 2's variables held), from the best plan, on its mesh and then the finer
   meshes while step 1 is slack-free but does not re-simulate. σ₁ > 0 at its least, or
   every start proven infeasible: cause ``step1``. A slack-free step 1 that fails the
   re-simulation on the finest mesh: ``failed``;
3. from an executable step 1 of phase 1, *phase 2* solves the whole problem with σ₁ held at
   0 (its bound), from phase 1's plan with σ₂ and s_m raised to satisfy their rows (the
   elastic start): a certificate (``stable``), cause ``step2`` or ``capture_point`` as in 1;
4. when phase 2 keeps no executable step 1 (IPOPT did not converge, or moved step 1 off
   it), step 2 is searched with phase 1's step 1 held (the step-2 starts of the planned
   step, below): classified as in 1; ``step2`` when every step-2 start is proven
   infeasible; ``failed`` when none converged (a search that did not finish is no label).

So the order is exact for the plans the search finds: the least σ₁ first, then σ₂ and the
margin with σ₁ at that least value; the weight ρ₁ ≫ ρ₂ only makes the first search end
there more often.

**The label-blind planned step** (``psv.stored_step: label_blind``). Step 1 is planned alone,
from the Hermite starts: least effort plus ``planner_capture_weight`` · d_cp(S2)² plus ρ₁ σ₁,
the rows of step 2 and the margin row free (the planner reads nothing of step 2). The plan
of least objective among the starts with the least σ₁ is the planned step (followed through
the finer meshes while it does not re-simulate). Then the PSV criterion is applied to that
step: the two-step problem with step 1 held at the planned step (its rows free, σ₁ = 0) and
the Hermite starts for step 2 from its S2. Causes as above: ``step1`` when the planner needs
σ₁, ``step2``, ``capture_point``; a certificate is ``stable``. The stored series are then the
planned step, whatever the label: they do not depend on the label.

With a warm-start library (``library.py``, ``psv.warm_start_library``), the first start of
the two-phase search is the certified plan of the library state nearest to S1 instead of
the first Hermite start. With ``psv.warm_start_max_iter``, IPOPT stops that start at this
many iterations instead of ``max_iter`` (a start that converges at all does so well
before; docs/psv.md). The other starts, the elastic restart (from that first start) and the
rule are unchanged. When the search from a library start would end failed, the cold first
start it replaced follows as a last attempt (with its elastic restart).

Starts are deterministic (the library is a fixed file), so the same state gives the same
outcome in any process and with either backend (the same NLP functions, compiled to C or
not, computing the same floating-point operations with the default C flags: see
``backend.py``).
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from step_viability.psv.certificate import NO_PLAN, PlanCheck, check_plan, post_impact_states
from step_viability.psv.library import PlanLibrary, warm_starts_of
from step_viability.psv.outcome import (
    CONVERGED,
    INFEASIBLE,
    PSVOutcome,
    rank,
    unresolved,
    verdict,
)
from step_viability.psv.params import PSVParams, cold_search
from step_viability.psv.problem import PSVProblem
from step_viability.psv.starts import elastic_guess, initial_guesses, resampled_guess
from step_viability.psv.transcription import ANGLE_BOUND
from step_viability.robot.model import N_Q


@dataclass(frozen=True)
class Bounds:
    """The IPOPT bounds of one phase of the search: on w (``lbw``, ``ubw``) and on g."""

    lbw: np.ndarray
    ubw: np.ndarray
    lbg: np.ndarray
    ubg: np.ndarray


def whole_problem(problem: PSVProblem) -> Bounds:
    """Both steps and the margin, as transcribed."""
    return Bounds(problem.lbw, problem.ubw, problem.lbg, problem.ubg)


def step1_alone(problem: PSVProblem, w: np.ndarray) -> Bounds:
    """Step 1 by itself: the rows of step 2 and the margin row free, step 2's variables,
    σ₂ and s_m held at their values in ``w`` (the slacks at 0)."""
    held = problem.variable_step != 1
    w = problem.pack(problem.unpack(w) | {"violation2": np.array([0.0]),
                                          "margin_slack": np.array([0.0])})
    free = problem.row_step != 1
    return Bounds(np.where(held, w, problem.lbw), np.where(held, w, problem.ubw),
                  np.where(free, -np.inf, problem.lbg), np.where(free, np.inf, problem.ubg))


def step1_held(problem: PSVProblem, w: np.ndarray) -> Bounds:
    """Step 2 and the margin from step 1 of ``w`` held (σ₁ at 0): the rows of step 1 free."""
    held = problem.variable_step == 1
    w = problem.pack(problem.unpack(w) | {"violation1": np.array([0.0])})
    free = problem.row_step == 1
    return Bounds(np.where(held, w, problem.lbw), np.where(held, w, problem.ubw),
                  np.where(free, -np.inf, problem.lbg), np.where(free, np.inf, problem.ubg))


def step1_slack_free(problem: PSVProblem) -> Bounds:
    """The whole problem with σ₁ held at 0 (phase 2)."""
    offset, _ = problem.blocks["violation1"]
    ubw = problem.ubw.copy()
    ubw[offset] = 0.0
    return Bounds(problem.lbw, ubw, problem.lbg, problem.ubg)


@dataclass(frozen=True)
class _Attempt:
    solver_status: str
    iterations: int
    check: PlanCheck | None = None
    w: np.ndarray | None = None
    objective: float = float("nan")


def _attempt(problem: PSVProblem, s1: np.ndarray, w0: np.ndarray,
             bounds: Bounds | None = None) -> _Attempt:
    b = bounds or whole_problem(problem)
    result = problem.solver(x0=np.clip(w0, b.lbw, b.ubw), p=s1, lbx=b.lbw, ubx=b.ubw,
                            lbg=b.lbg, ubg=b.ubg)
    stats = problem.solver.stats()
    status, iterations = stats["return_status"], int(stats.get("iter_count", 0))
    if status not in CONVERGED:
        return _Attempt(status, iterations)
    w = np.asarray(result["x"]).ravel()
    f = float(result["f"])
    return _Attempt(status, iterations, check_plan(problem, s1, w, f), w, f)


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


def _refine(attempt: _Attempt, solved_on: PSVProblem, s1: np.ndarray,
            refined: Sequence[PSVProblem],
            attempts: list[_Attempt]) -> tuple[_Attempt, PSVProblem]:
    """Follow an unresolved plan through the finer meshes: resample it onto the next mesh and
    solve there, until its plan is a certificate, is no longer unresolved (it needs the
    slack or has margin ≥ 0: resolved the other way), or the finest mesh is reached. Returns
    the last converged attempt and its problem (the input when no refinement converged)."""
    for fine in refined:
        if not unresolved(attempt.check, solved_on.settings):
            break
        next_attempt = _attempt(fine, s1, resampled_guess(fine, solved_on.unpack(attempt.w)))
        attempts.append(next_attempt)
        if next_attempt.check is None:
            break
        attempt, solved_on = next_attempt, fine
    return attempt, solved_on


@dataclass(frozen=True)
class _Step1:
    """What a search of step 1 alone found: ``found`` is ``executable``, ``none`` (σ₁ > 0 at
    its least, or every start proven infeasible), ``unresolved`` (slack-free, no
    re-simulation on the finest mesh) or ``no_convergence``."""

    found: str
    attempt: _Attempt | None = None
    problem: PSVProblem | None = None


def _step1_order(attempt: _Attempt, settings: PSVParams) -> tuple:
    check = attempt.check
    free = check.step1_slack_free(settings)
    return (not free, attempt.objective if free else check.constraint_violation_step1)


def _search_step1(problem: PSVProblem, s1: np.ndarray, starts: Sequence[np.ndarray],
                  refined: Sequence[PSVProblem], attempts: list[_Attempt]) -> _Step1:
    """Step 1 alone (:func:`step1_alone`) from each of ``starts`` on ``problem``: the plan
    of least objective among those of least σ₁ (slack-free first), followed through the
    finer meshes of ``refined`` while its step 1 is slack-free but does not re-simulate."""
    best: _Attempt | None = None
    for w0 in starts:
        attempt = _attempt(problem, s1, w0, step1_alone(problem, w0))
        attempts.append(attempt)
        if attempt.check is not None and (
                best is None or _step1_order(attempt, problem.settings)
                < _step1_order(best, problem.settings)):
            best = attempt
    if best is None:
        infeasible = all(a.solver_status == INFEASIBLE for a in attempts[-len(starts):])
        return _Step1("none" if infeasible else "no_convergence")
    on = problem
    for fine in (None, *refined):
        if fine is not None:
            w0 = resampled_guess(fine, on.unpack(best.w))
            attempt = _attempt(fine, s1, w0, step1_alone(fine, w0))
            attempts.append(attempt)
            if attempt.check is None:
                break
            best, on = attempt, fine
        if not best.check.step1_slack_free(on.settings):
            return _Step1("none", best, on)
        if best.check.step1_executable(on.settings):
            return _Step1("executable", best, on)
    return _Step1("unresolved", best, on)


def _classified(check: PlanCheck, settings: PSVParams) -> tuple[str, str | None, str]:
    """(status, cause, reason) of a plan whose step 1 is executable."""
    if check.is_certificate(settings):
        return "stable", None, "certificate"
    if check.slack_free(settings):
        return "unstable", "capture_point", "step 1 and step 2 within the bounds, margin >= 0"
    return "unstable", "step2", "executable step 1, step 2 needs the fall slack"


def _outcome(status: str, cause: str | None, reason: str, attempts: Sequence[_Attempt],
             started: float, default_mesh: int, attempt: _Attempt | None = None,
             on: PSVProblem | None = None, certificate_attempt: int | None = None,
             ) -> PSVOutcome:
    """The outcome of a search that made ``attempts`` since ``started`` (perf_counter), its
    plan that of ``attempt`` solved on ``on``; the reason names a mesh other than
    ``default_mesh``."""
    if attempt is not None and on.settings.intervals_per_step != default_mesh:
        reason += f" on the refined mesh of {on.settings.intervals_per_step} intervals"
    return PSVOutcome(
        status=status, cause=cause, reason=reason,
        plan=NO_PLAN if attempt is None else attempt.check,
        solver_status=(attempt.solver_status if attempt is not None
                       else attempts[-1].solver_status if attempts else ""),
        iterations=sum(a.iterations for a in attempts), attempts=len(attempts),
        certificate_attempt=certificate_attempt, wall_time_s=time.perf_counter() - started,
        solution=None if attempt is None else on.unpack(attempt.w))


def solve_psv(problem: PSVProblem, s1: np.ndarray, guesses: Sequence[np.ndarray] | None = None,
              refined: Sequence[PSVProblem] = (), library: PlanLibrary | None = None,
              warm: PSVProblem | None = None) -> PSVOutcome:
    """Label the post-impact state S1 = (q1..q5, q̇1..q̇5) with the PSV criterion and the
    two-phase search of the module docstring.

    The starts ``guesses`` (default :func:`initial_guesses`, whose first start is replaced
    by the library's nearest certified plan when a ``library`` is given; see ``library.py``)
    are tried in order until one gives a certificate; if none converged (and not all
    proved infeasibility), the elastic restart from the first start follows
    (``elastic_restart``). A start whose plan is slack-free with a negative margin but fails
    the re-simulation (a plan the mesh does not resolve) is followed through the finer
    meshes of ``refined`` (:func:`_refine`) before the next start; the refined plan then
    stands for it. The best plan of all attempts (``rank``) then goes through the phases
    of the module docstring, which give an unstable label its cause; a state outside the
    variable bounds is unstable without a search (:func:`bound_violated_by_s1`).

    When the search with a ``library`` would end without a conclusion (failed), the cold
    first start that the library's plan replaced is tried, and its elastic restart if it
    does not converge either. ``warm`` (the same NLP with another iteration limit:
    ``warm_start_max_iter``, see :func:`label_state`) solves the library's start, and
    nothing else."""
    s1 = np.asarray(s1, dtype=float)
    settings = problem.settings
    starts = list(guesses) if guesses is not None else initial_guesses(problem, s1)
    library_start = (library.start_for(s1)
                     if guesses is None and library is not None else None)
    fallbacks: list[np.ndarray] = []  # tried in order if the outcome would fail
    first_on = problem
    if library_start is not None:
        first_on = warm or problem
        fallbacks.append(starts[0])
        starts[0] = library_start
    if not starts:
        raise ValueError("solve_psv needs at least one start")
    clock = time.perf_counter()
    attempts: list[_Attempt] = []
    suffix = ""  # says so when the cold first start followed the library's

    def outcome(status: str, cause: str | None, reason: str, attempt: _Attempt | None = None,
                on: PSVProblem = problem, certificate_attempt: int | None = None,
                ) -> PSVOutcome:
        result = _outcome(status, cause, reason, attempts, clock,
                          settings.intervals_per_step, attempt, on, certificate_attempt)
        return dataclasses.replace(result, reason=result.reason + suffix)

    outside = bound_violated_by_s1(settings, s1)
    if outside is not None:
        return outcome("unstable", "step1", outside)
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
        order = rank(attempt.check, solved_on.settings)
        if best is None or order < best[0]:
            best = (order, attempt, solved_on, len(attempts))
        return attempt.check.is_certificate(solved_on.settings)

    def undecided() -> bool:
        """No conclusion yet: nothing converged and not all proved infeasibility, or the best
        plan is unresolved (the outcome would be failed)."""
        if best is None:
            return not all(a.solver_status == INFEASIBLE for a in attempts)
        return unresolved(best[1].check, best[2].settings)

    any(run(w0, first_on if i == 0 else problem)  # any() stops at the first certificate
        for i, w0 in enumerate(starts))
    if best is None and settings.elastic_restart and undecided():
        run(elastic_guess(problem, s1, starts[0]))
    for w0 in fallbacks:
        if not undecided():  # the outcome would no longer be failed
            break
        run(w0)
        followed = "the cold first start"
        if best is None and settings.elastic_restart and undecided():
            run(elastic_guess(problem, s1, w0))
            followed += " and its elastic restart"
        suffix = f" (no conclusion from the library's start: {followed} followed)"
    if best is None:
        if all(a.solver_status == INFEASIBLE for a in attempts):
            return outcome("unstable", "step1", "every start proven infeasible")
        return outcome("failed", None, "no start converged")
    _, attempt, solved_on, number = best
    check = attempt.check
    if check.is_certificate(solved_on.settings) or unresolved(check, solved_on.settings):
        status, reason = verdict(check, solved_on.settings, settings)
        return outcome(status, None, reason, attempt, solved_on,
                       number if status == "stable" else None)
    if check.step1_executable(solved_on.settings):
        return outcome(*_classified(check, solved_on.settings), attempt, solved_on)
    phase1 = _search_step1(solved_on, s1, [attempt.w],
                           [fine for fine in refined if fine.settings.intervals_per_step
                            > solved_on.settings.intervals_per_step], attempts)
    if phase1.found == "unresolved":
        return outcome("failed", None, "slack-free step 1 fails the re-simulation check",
                       phase1.attempt, phase1.problem)
    if phase1.found != "executable":  # σ₁ > 0 at its least, or phase 1 did not converge
        least = phase1.attempt if phase1.found == "none" and phase1.attempt else attempt
        on = phase1.problem if least is phase1.attempt else solved_on
        return outcome("unstable", "step1", "no step 1 within the bounds (least σ₁ > 0)",
                       least, on)
    on, step1 = phase1.problem, phase1.attempt.w
    final = _attempt(on, s1, _phase2_start(on, s1, step1), step1_slack_free(on))
    attempts.append(final)
    if final.check is not None and final.check.step1_executable(on.settings):
        status, cause, reason = _classified(final.check, on.settings)
        return outcome(status, cause, reason, final, on,
                       len(attempts) if status == "stable" else None)
    # phase 2 kept no executable step 1: step 2 from the executable step 1 of phase 1, held
    step2 = _search_step2(on, s1, step1, attempts)
    if step2.best is None:
        if step2.infeasible:
            return outcome("unstable", "step2", "executable step 1, every step-2 start from "
                           "it proven infeasible", phase1.attempt, on)
        return outcome("failed", None, "executable step 1, no step-2 start from it converged",
                       phase1.attempt, on)
    status, cause, reason = _classified(step2.best.check, on.settings)
    return outcome(status, cause, reason, step2.best, on,
                   step2.number if status == "stable" else None)


def _phase2_start(problem: PSVProblem, s1: np.ndarray, step1: np.ndarray) -> np.ndarray:
    """The start of phase 2 from the decision vector ``step1`` of phase 1 (its step 2 as the
    search left it, σ₂ and s_m at 0): σ₂ and s_m raised to the least values that satisfy the
    rows of step 2 and the margin (:func:`elastic_guess`), σ₁ at 0 (its bound), so IPOPT
    starts inside every inequality that a slack relaxes."""
    values = problem.unpack(elastic_guess(problem, s1, step1))
    return problem.pack(values | {"violation1": np.array([0.0])})


@dataclass(frozen=True)
class _Step2:
    """What a search of step 2 with step 1 held found: the best converged attempt (``rank``)
    and its attempt number, or none, then whether every start proved infeasibility."""

    best: _Attempt | None
    number: int | None
    infeasible: bool


def _search_step2(problem: PSVProblem, s1: np.ndarray, plan: np.ndarray,
                  attempts: list[_Attempt]) -> _Step2:
    """Step 2 and the margin with step 1 of ``plan`` held (:func:`step1_held`), from the
    starts of :func:`_step2_starts` in order until a certificate, then (``elastic_restart``,
    if none converged) the elastic restart from the first."""
    settings = problem.settings
    held = step1_held(problem, plan)
    starts = _step2_starts(problem, s1, plan)
    best: tuple | None = None
    tried = []
    for w0 in starts:
        attempt = _attempt(problem, s1, w0, held)
        attempts.append(attempt)
        tried.append(attempt)
        if attempt.check is not None:
            order = rank(attempt.check, settings)
            if best is None or order < best[0]:
                best = (order, attempt, len(attempts))
            if attempt.check.is_certificate(settings):
                break
    if best is None and settings.elastic_restart:
        attempt = _attempt(problem, s1, elastic_guess(problem, s1, starts[0]), held)
        attempts.append(attempt)
        if attempt.check is not None:
            best = (None, attempt, len(attempts))
    if best is None:
        return _Step2(None, None, all(a.solver_status == INFEASIBLE for a in tried))
    return _Step2(best[1], best[2], False)


def _step2_starts(problem: PSVProblem, s1: np.ndarray, plan: np.ndarray) -> list[np.ndarray]:
    """The starts of the criterion on a planned step: step 1 of ``plan``, and for step 2 the
    Hermite paths of :func:`initial_guesses` from the plan's S2 (their step 1, moved)."""
    values = problem.unpack(plan)
    s2, _ = post_impact_states(problem, values)
    starts = []
    for guess in initial_guesses(problem, s2):
        from_s2 = problem.unpack(guess)
        step2 = {name[:-1] + "2": value for name, value in from_s2.items()
                 if name.endswith("1")}
        starts.append(problem.pack(values | step2 | {"violation1": np.array([0.0]),
                                                      "violation2": np.array([0.0]),
                                                      "margin_slack": np.array([0.0])}))
    return starts


def label_planned_step(problem: PSVProblem, s1: np.ndarray,
                       refined: Sequence[PSVProblem] = ()) -> PSVOutcome:
    """Label S1 by the PSV criterion applied to its label-blind planned step (the module
    docstring, ``psv.stored_step: label_blind``): plan step 1 alone, then search step 2
    with step 1 held."""
    s1 = np.asarray(s1, dtype=float)
    settings = problem.settings
    clock = time.perf_counter()
    attempts: list[_Attempt] = []

    def outcome(status: str, cause: str | None, reason: str, attempt: _Attempt | None,
                on: PSVProblem, certificate_attempt: int | None = None) -> PSVOutcome:
        return _outcome(status, cause, reason, attempts, clock, settings.intervals_per_step,
                        attempt, on, certificate_attempt)

    outside = bound_violated_by_s1(settings, s1)
    if outside is not None:
        return outcome("unstable", "step1", outside, None, problem)
    planned = _search_step1(problem, s1, initial_guesses(problem, s1), refined, attempts)
    if planned.found == "no_convergence":
        return outcome("failed", None, "the planner did not converge", None, problem)
    if planned.found == "unresolved":
        return outcome("failed", None, "slack-free planned step fails the re-simulation check",
                       planned.attempt, planned.problem)
    if planned.found == "none":
        reason = ("every planner start proven infeasible" if planned.attempt is None
                  else "the planned step needs the fall slack (least σ₁ > 0)")
        return outcome("unstable", "step1", reason, planned.attempt, planned.problem or problem)
    on = planned.problem
    step2 = _search_step2(on, s1, planned.attempt.w, attempts)
    if step2.best is None:
        if step2.infeasible:
            return outcome("unstable", "step2", "every step-2 start proven infeasible",
                           planned.attempt, on)
        return outcome("failed", None, "no step-2 start converged", planned.attempt, on)
    status, cause, reason = _classified(step2.best.check, on.settings)
    return outcome(status, cause, reason, step2.best, on,
                   step2.number if status == "stable" else None)


def refined_settings(settings: PSVParams) -> list[PSVParams]:
    """The settings of each refinement mesh (``refinement_intervals``), coarse to fine."""
    return [settings.model_copy(update={"intervals_per_step": n, "refinement_intervals": ()})
            for n in settings.refinement_intervals]


def label_state(settings: PSVParams, s1: np.ndarray, backend: str | None = None,
                library: PlanLibrary | None = None) -> PSVOutcome:
    """:func:`solve_psv` (or :func:`label_planned_step`, with ``psv.stored_step:
    label_blind``) on the process's cached problems of ``settings`` (and of its refinement
    meshes), with the warm starts of ``library`` if any, the library's start solved with
    IPOPT's limit at ``warm_start_max_iter`` when that is set: how the pipeline, the command
    line and the benchmarks label a state."""
    from step_viability.psv.backend import cached_problem

    refined = [cached_problem(fine, backend) for fine in refined_settings(settings)]
    if settings.stored_step == "label_blind":
        return label_planned_step(cached_problem(settings, backend), s1, refined)
    limit = settings.warm_start_max_iter
    warm = (cached_problem(settings.model_copy(update={"max_iter": limit}), backend)
            if library is not None and limit is not None and limit != settings.max_iter
            else None)
    return solve_psv(cached_problem(settings, backend), s1, refined=refined, library=library,
                     warm=warm)


def library_plan(settings: PSVParams, s1: np.ndarray,
                 backend: str | None = None) -> tuple[PSVOutcome, np.ndarray | None]:
    """The cold-search outcome of S1 (:func:`label_state` without a library) and the plan a
    library keeps of it, as a decision vector of the default problem: a certificate on the
    default mesh; else None."""
    from step_viability.psv.backend import cached_problem

    outcome = label_state(settings, s1, backend)
    on_default_mesh = (outcome.solution is not None and
                       outcome.solution["q1"].shape[1] == settings.intervals_per_step + 1)
    if not (on_default_mesh and outcome.status == "stable"):
        return outcome, None
    return outcome, cached_problem(settings, backend).pack(outcome.solution)


def build_library(settings: PSVParams, states: np.ndarray,
                  backend: str | None = None) -> PlanLibrary | None:
    """The warm starts (``library.py``) of the search of ``settings`` from the library
    ``states`` labelled in this process with the cold search (:func:`library_plan`); the
    pipeline's library stage does the same on Dask."""
    cold = cold_search(settings)
    labelled = [library_plan(cold, s1, backend) for s1 in np.asarray(states, dtype=float)]
    return warm_starts_of(settings, states, [outcome.status for outcome, _ in labelled],
                          [plan for _, plan in labelled])
