"""The outcome of a PSV search and the labelling rule that turns its plans into a label.

* **stable** — the search found a *certificate* (``certificate.py``).
* **unstable** — no certificate after the whole search: every start of
  ``initial_guess_fractions`` was tried (an unresolved plan followed through the finer
  meshes of ``refinement_intervals`` first), no plan is unresolved, and at least one
  converged to a plan that needs a fall slack or has margin ≥ 0 (the robot falls, or
  steps on without bringing the capture point closer; the plan may be the elastic
  restart's), or all of them ended with IPOPT's ``Infeasible_Problem_Detected``.
  Every unstable outcome has a ``cause`` (:data:`CAUSES`, see ``search.py``):
  ``step1`` (no step 1 within the bounds: σ₁ > 0 at its least), ``step2`` (an executable
  step 1, but no step 2 from it within the bounds) or ``capture_point`` (both steps within
  the bounds, the margin not met). "Unstable" is only as good as the search:
  ``benchmarks/label_audit.py`` measures how often a much stronger one finds a
  certificate anyway.
* **failed** — no conclusion: no start converged (the elastic restart included) and
  infeasibility was not proven for all of them, or the best plan is slack-free with a
  negative margin but fails the re-simulation check on every mesh it was solved on. A
  failure is an outcome, not a label.

The outcome reports the best plan of all attempts (:func:`rank`).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from step_viability.psv.certificate import PlanCheck
from step_viability.psv.params import PSVParams

CONVERGED = ("Solve_Succeeded", "Solved_To_Acceptable_Level")


INFEASIBLE = "Infeasible_Problem_Detected"
CAUSES = ("step1", "step2", "capture_point")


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
    cause: str | None = None
    solution: dict[str, np.ndarray] | None = field(default=None, repr=False)

    @property
    def label(self) -> int | None:
        """1 = stable (positive class), 0 = unstable, None when failed."""
        return {"stable": 1, "unstable": 0}.get(self.status)

    def record(self) -> dict[str, Any]:
        """The outcome as one flat mapping (the plan's figures beside the search's), as the
        label rows, the command line and the benchmarks store it."""
        return {"status": self.status, "cause": self.cause, "reason": self.reason,
                **asdict(self.plan),
                "solver_status": self.solver_status, "iterations": self.iterations,
                "attempts": self.attempts, "certificate_attempt": self.certificate_attempt,
                "wall_time_s": self.wall_time_s}


def unresolved(check: PlanCheck, settings: PSVParams) -> bool:
    """A slack-free plan with a negative margin that fails the re-simulation: the mesh does
    not resolve it, so the next step of the search is a finer mesh, not another start."""
    return (check.slack_free(settings) and check.margin < 0
            and not check.is_certificate(settings))


def rank(check: PlanCheck, settings: PSVParams) -> tuple:
    """Order of converged attempts: certificates, then unresolved plans (slack-free with a
    negative margin), then slack-free plans by margin, then plans whose step 1 is
    slack-free by the violation of step 2, then the rest by the violation of step 1."""
    slack_free = check.slack_free(settings)
    step1_free = check.step1_slack_free(settings)
    return (not check.is_certificate(settings), not unresolved(check, settings),
            not slack_free, not step1_free,
            check.margin if slack_free else check.constraint_violation_step2 if step1_free
            else check.constraint_violation_step1)


def verdict(check: PlanCheck, solved_with: PSVParams, settings: PSVParams) -> tuple[str, str]:
    """The status and reason of a search whose best plan is ``check`` (solved with
    ``solved_with``, the settings of its mesh; ``settings`` those of the search)."""
    if check.is_certificate(solved_with):
        return "stable", "certificate"
    if unresolved(check, solved_with):
        return "failed", "slack-free plan fails the re-simulation check"
    if check.slack_free(settings):
        return "unstable", "no certificate: best plan has margin >= 0"
    if check.step1_slack_free(settings):
        return "unstable", "no certificate: step 2 of the best plan needs the fall slack"
    return "unstable", "no certificate: step 1 of the best plan needs the fall slack"
