"""The certificate of a PSV plan: its figures, recomputed from the plan alone.

A plan w of the two-step NLP (``transcription.py``) for the state S1 is a *certificate* when

1. it meets every constraint and bound with all slacks set to zero, within
   ``constraint_tolerance + violation_tolerance`` in the slack's units (m, rad, m·g for
   forces, m·1 m/s for impulses; N·m for the dynamics residuals),
2. its capture-point margin m = |d_cp(S3)| − |d_cp(S_ref)| < 0 (exact |·|), and
3. it re-simulates: its planned torques drive the full dynamics from S1 (open loop, RK4) to
   within ``max_resimulation_error`` rad of the planned angles over step 1.

:func:`check_plan` recomputes each figure from the plan, independently of IPOPT's report.
"""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import numpy as np

from step_viability.psv.params import PSVParams
from step_viability.psv.problem import PSVProblem
from step_viability.psv.trajectory import resimulate_step
from step_viability.psv.transcription import cp_offset
from step_viability.robot.impact import relabel
from step_viability.robot.model import N_Q

SLACKS = ("violation1", "violation2", "margin_slack")
FALL_SLACKS = {1: "violation1", 2: "violation2"}


@dataclass(frozen=True)
class PlanCheck:
    """The certificate figures of one plan, recomputed from the plan itself.

    ``constraint_violation_step1`` (``…_step2``) is the largest violation of a constraint
    row or variable bound of step 1 and its impact (step 2 and its impact) with every slack
    at zero, each row divided by its fall-slack coefficient (so in m, rad, m·g or m·1 m/s;
    plain units for rows the slack does not relax). The margin row is left out: the exact
    margin is checked instead. ``violation_step1`` and ``violation_step2`` are the plan's
    slacks σ₁, σ₂. ``resimulation_error`` (step 1 only) is NaN when step 1 is not slack-free
    (it was not re-simulated)."""

    margin: float
    d_cp_reference: float
    d_cp_S3: float
    violation_step1: float
    violation_step2: float
    constraint_violation_step1: float
    constraint_violation_step2: float
    resimulation_error: float
    cost: float
    T1: float
    T2: float

    @property
    def constraint_violation(self) -> float:
        return max(self.constraint_violation_step1, self.constraint_violation_step2)

    def is_certificate(self, settings: PSVParams) -> bool:
        """All three checks of the labelling rule pass."""
        return (self.slack_free(settings) and self.margin < 0
                and self.resimulation_error <= settings.max_resimulation_error)

    def slack_free(self, settings: PSVParams) -> bool:
        """Both steps keep every row with the slacks at zero."""
        return self.constraint_violation <= _tolerance(settings)

    def step1_slack_free(self, settings: PSVParams) -> bool:
        return self.constraint_violation_step1 <= _tolerance(settings)

    def step1_executable(self, settings: PSVParams) -> bool:
        """Step 1 keeps every row of step 1 and its impact with σ₁ = 0 and re-simulates."""
        return (self.step1_slack_free(settings)
                and self.resimulation_error <= settings.max_resimulation_error)


def _tolerance(settings: PSVParams) -> float:
    return settings.constraint_tolerance + settings.violation_tolerance


NO_PLAN = PlanCheck(*(float("nan"),) * len(fields(PlanCheck)))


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


def without_slacks(problem: PSVProblem, w: np.ndarray, **slacks: float) -> np.ndarray:
    values = problem.unpack(w) | {name: np.array([slacks.get(name, 0.0)]) for name in SLACKS}
    return problem.pack(values)


def plain_rows(problem: PSVProblem, s1: np.ndarray, w: np.ndarray) -> np.ndarray:
    """The constraint rows g of the plan ``w`` with every slack at zero."""
    g_of = problem.solver.get_function("nlp_g")
    return np.asarray(g_of(without_slacks(problem, w), s1)).ravel()


def constraint_violation(problem: PSVProblem, s1: np.ndarray,
                         w: np.ndarray) -> tuple[float, float]:
    """Largest violation of a constraint row or variable bound of step 1 and of step 2 of
    the plan ``w`` with every slack at zero (see :class:`PlanCheck`), the margin row
    excluded; a bound of neither step (the margin slack's) counts for both."""
    plain = plain_rows(problem, s1, w)
    scale = np.maximum(np.abs(problem.row_fall_coefficient), 1.0)
    excess = np.maximum(problem.lbg - plain, plain - problem.ubg) / scale
    free = without_slacks(problem, w)
    bounds = np.maximum(problem.lbw - free, free - problem.ubw)

    def worst(k: int) -> float:
        values = np.concatenate([excess[problem.row_step == k],
                                 bounds[np.isin(problem.variable_step, (0, k))], [0.0]])
        return float(np.max(np.nan_to_num(values, nan=np.inf)))  # a NaN row is violated

    return worst(1), worst(2)


def check_plan(problem: PSVProblem, s1: np.ndarray, w: np.ndarray,
               objective: float | None = None) -> PlanCheck:
    """The certificate figures of the plan ``w`` for S1, computed from the plan alone.

    The re-simulation (the costly check) runs only when step 1 is slack-free. ``objective``
    (IPOPT's f) gives the cost: f without the slack penalties."""
    settings = problem.settings
    sol = problem.unpack(w)
    s2, s3 = post_impact_states(problem, sol)
    reference = s2 if settings.margin_reference == "S2" else s1
    d2 = _cp_distance(problem, reference[:N_Q], reference[N_Q:])
    d3 = _cp_distance(problem, s3[:N_Q], s3[N_Q:])
    sigma1, sigma2 = float(sol["violation1"][0]), float(sol["violation2"][0])
    cost = float("nan") if objective is None else (
        objective - settings.margin_penalty * float(sol["margin_slack"][0])
        - settings.step1_violation_penalty * sigma1 - settings.violation_penalty * sigma2)
    step1, step2 = constraint_violation(problem, s1, w)
    check = PlanCheck(margin=d3 - d2, d_cp_reference=d2, d_cp_S3=d3, violation_step1=sigma1,
                      violation_step2=sigma2, constraint_violation_step1=step1,
                      constraint_violation_step2=step2, resimulation_error=float("nan"),
                      cost=cost, T1=float(sol["T1"][0]), T2=float(sol["T2"][0]))
    if check.step1_slack_free(settings):
        check = replace(check, resimulation_error=resimulate_step(problem.model, sol))
    return check
