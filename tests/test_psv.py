"""The PSV engine: labels of clear cases, dynamic consistency, reproducibility, 1 kHz channels."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from step_viability.dataset.grid import closure_q5
from step_viability.psv.backend import cached_problem
from step_viability.psv.certificate import post_impact_states
from step_viability.psv.channels import CHANNELS
from step_viability.psv.outcome import CONVERGED
from step_viability.psv.params import PSVParams
from step_viability.psv.search import solve_psv
from step_viability.psv.trajectory import planned_channels, resimulate_step
from step_viability.robot.model import build_model
from step_viability.robot.parameters import RABBIT


def _state(q1: float, q2: float, q3: float, q4: float, speeds: list[float]) -> np.ndarray:
    """A post-impact state with both feet on the ground (Q5 from the closure)."""
    return np.array([q1, q2, q3, q4, closure_q5(q1, q2, q4, RABBIT.l), *speeds])


# near-upright, slow forward motion
VIABLE = _state(0.0, 0.314, 0.0, 0.0, [-1.0] * 5)
# falling forward fast: stance tibia pitched 54° forward, trunk 36°, CoM low and ahead
UNVIABLE = _state(-0.942, 0.314, -0.628, 0.0, [-6.0] * 5)


@pytest.fixture(scope="module")
def problem():
    return cached_problem(PSVParams())


@pytest.fixture(scope="module")
def viable_outcome(problem):
    return solve_psv(problem, VIABLE)


def test_unviable_state_is_falling_forward_with_the_com_ahead():
    com = np.asarray(build_model().com(UNVIABLE[:5], UNVIABLE[5:])).ravel()
    assert com[0] > 0.1 and com[2] > 1.5  # ahead of the stance foot and moving forward fast
    assert com[1] < 0.27  # 78% of the standing CoM height


def test_clearly_viable_condition_is_stable(viable_outcome):
    assert viable_outcome.status == "stable"
    assert viable_outcome.label == 1
    assert viable_outcome.solver_status in CONVERGED
    assert viable_outcome.plan.margin < 0
    assert viable_outcome.plan.d_cp_S3 < viable_outcome.plan.d_cp_reference


def test_clearly_unviable_condition_is_unstable(problem):
    outcome = solve_psv(problem, UNVIABLE)
    assert outcome.status == "unstable"
    assert outcome.label == 0
    assert outcome.solver_status in CONVERGED
    # the robot cannot keep its posture and contact limits in step 1: its fall slack is
    # active at its least (the cause step1)
    assert outcome.cause == "step1"
    assert outcome.plan.violation_step1 > problem.settings.violation_tolerance
    # "unstable" comes only after the whole search: every start, then phase 1
    assert outcome.attempts > len(problem.settings.initial_guess_fractions)
    assert outcome.certificate_attempt is None


def test_plan_respects_torque_limits_and_touchdown(problem, viable_outcome):
    sol = viable_outcome.solution
    model = problem.model
    assert np.abs(sol["u1"]).max() <= RABBIT.u_max + 1e-6
    foot = np.asarray(model.swing_foot(sol["q1"][:, -1], sol["dq1"][:, -1])).ravel()
    assert foot[1] == pytest.approx(0.0, abs=1e-4)
    settings = problem.settings
    assert settings.min_step_length - 1e-4 <= foot[0] <= settings.max_step_length + 1e-4
    assert foot[3] <= 1e-4
    lo, hi = problem.settings.step_duration
    assert lo - 1e-9 <= viable_outcome.plan.T1 <= hi + 1e-9


def test_post_impact_states_follow_the_impact_map(problem, viable_outcome):
    from step_viability.robot.impact import impact_map

    sol = viable_outcome.solution
    s2, _ = post_impact_states(problem, sol)
    expected = impact_map(problem.model, sol["q1"][:, -1], sol["dq1"][:, -1])
    np.testing.assert_allclose(s2[:5], expected.q, atol=1e-10)
    # the NLP meets the impact equations to constraint_tolerance (1e-4 in momentum units):
    # a few mrad/s on the light tibiae
    np.testing.assert_allclose(s2[5:], expected.dq, atol=5e-3)


def test_planned_step_is_dynamically_consistent(problem, viable_outcome):
    """Open-loop RK4 with the planned torques stays within 0.05 rad of the plan."""
    assert resimulate_step(problem.model, viable_outcome.solution) < 0.05


def test_planned_channels_at_1khz(problem, viable_outcome):
    channels = planned_channels(problem.model, viable_outcome.solution)
    assert tuple(channels) == CHANNELS
    n = int(np.floor(viable_outcome.plan.T1 * 1000 + 1e-9)) + 1
    assert all(len(v) == n for v in channels.values())
    np.testing.assert_allclose([channels[f"Q{i}"][0] for i in range(1, 6)], VIABLE[:5], atol=1e-9)
    assert channels["PSW_y"][0] == pytest.approx(0.0, abs=1e-9)
    assert channels["PSW_y"][-1] == pytest.approx(0.0, abs=2e-3)
    assert channels["PSW_y"][1:-1].min() >= -1e-3
    # the 1 kHz samples interpolate the collocation nodes
    sol = viable_outcome.solution
    h = viable_outcome.plan.T1 / (sol["q1"].shape[1] - 1)
    node = 3
    t_node = node * h
    i = int(round(t_node * 1000))
    assert abs(i / 1000 - t_node) < 5e-4
    np.testing.assert_allclose(channels["Q3"][i], sol["q1"][2, node], atol=0.02)
    # the capture point follows its definition on every sample
    omega = np.sqrt(RABBIT.g / channels["CoM_y"])
    np.testing.assert_allclose(channels["CP_x"], channels["CoM_x"] + channels["dCoM_x"] / omega)


_SUBPROCESS = """
import json, sys
import numpy as np
from step_viability.psv.backend import build_problem
from step_viability.psv.params import PSVParams
from step_viability.psv.search import solve_psv
state = np.array(json.loads(sys.argv[1]))
outcome = solve_psv(build_problem(PSVParams()), state)
print(json.dumps({"status": outcome.status, "margin": outcome.plan.margin}))
"""


def test_same_condition_same_label_in_two_processes(viable_outcome):
    results = []
    for _ in range(2):
        out = subprocess.run([sys.executable, "-c", _SUBPROCESS, json.dumps(VIABLE.tolist())],
                             capture_output=True, text=True, check=True)
        results.append(json.loads(out.stdout.strip().splitlines()[-1]))
    assert results[0]["status"] == results[1]["status"] == viable_outcome.status
    assert results[0]["margin"] == pytest.approx(results[1]["margin"], abs=1e-6)
    assert results[0]["margin"] == pytest.approx(viable_outcome.plan.margin, abs=1e-6)


def test_failed_solve_is_an_outcome_not_a_label():
    settings = PSVParams(max_iter=10)
    outcome = solve_psv(cached_problem(settings), UNVIABLE)
    assert outcome.status == "failed"
    assert outcome.label is None
    # every start, then the elastic restart (no start converged): none within 10 iterations
    assert outcome.attempts == len(settings.initial_guess_fractions) + 1
    assert np.isnan(outcome.plan.margin)
    assert outcome.iterations >= 10


@pytest.mark.parametrize(
    ("field", "value"),
    [("step_duration", (0.5, 0.2)), ("initial_guess_fractions", (1.3,)),
     ("refinement_intervals", (24, 12)), ("refinement_intervals", (8,)),
     ("intervals_per_step", 2), ("min_step_length", 0.5), ("unknown_option", 1)],
)
def test_bad_settings_are_rejected_naming_the_parameter(field, value):
    with pytest.raises(ValueError, match=field):
        PSVParams(**{field: value})
