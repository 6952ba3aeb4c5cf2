"""Labels as certificates: a stable label carries a plan that any reader can re-check."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
import yaml

from conftest import TINY_OVERRIDES
from step_viability.config import load_params
from step_viability.dataset.filters import capture_ratio
from step_viability.dataset.grid import closure_q5
from step_viability.dataset.params import FilterParams
from step_viability.psv import search
from step_viability.psv.backend import cached_problem
from step_viability.psv.certificate import check_plan, constraint_violation, without_slacks
from step_viability.psv.params import PSVParams, cold_search
from step_viability.psv.search import bound_violated_by_s1, label_state, solve_psv
from step_viability.psv.starts import (
    elastic_guess,
    initial_guesses,
    resampled_guess,
    start_durations,
)
from step_viability.psv.trajectory import resimulate_step
from step_viability.robot.model import N_Q, build_model, forward_dynamics
from step_viability.robot.parameters import RABBIT

# Two conditions the first-converged-attempt labeller called unstable although viable plans
# exist under the bounds of the time, step durations in [0.15, 0.45] s. 2331927 was also
# reported viable with both steps in [0.25, 0.45] s: that
# plan exists at 12 intervals but re-simulates 0.9-1.2 rad off, and at 24 and 36 intervals
# every start needs the fall slack, so it is no certificate (docs/psv.md).
REGRESSION = {
    2331927: ([-0.628, 1.256, -0.314, -0.942, -1.011, -6, -9, -3, -9, -9], (0.15, 0.45)),
    3022646: ([-0.314, 0.314, 0, 0, -0.446, -3, -3, -6, -15, -6], (0.15, 0.45)),
}
# the settings in force when they were found
ISSUE_SETTINGS = PSVParams(friction_coefficient=1.0, trunk_range=(-np.pi / 2, np.pi / 4),
                             max_angular_velocity=20.0, min_com_height=0.231,
                             max_step_length=0.38)


def _state(q1: float, q2: float, q3: float, q4: float, speeds: list[float]) -> np.ndarray:
    return np.array([q1, q2, q3, q4, closure_q5(q1, q2, q4, RABBIT.l), *speeds])


VIABLE = _state(0.0, 0.314, 0.0, 0.0, [-1.0] * 5)
# falling forward fast: stance tibia pitched 54° forward, trunk 36°, CoM low and ahead
UNVIABLE = _state(-0.942, 0.314, -0.628, 0.0, [-6.0] * 5)
# leaning 72° forward and still pitching forward, 0.47 rad outside trunk_range: condition
# 4222106 of the calibrated pool, on which no start of params.yaml's search converges
UNVIABLE_TRUNK = _state(0.0, 0.942, -1.256, 0.314, [-3.0, -6.0, -9.0, -6.0, -6.0])
GRID_STATES = [np.array(s, dtype=float) for s, _ in REGRESSION.values()] + [
    VIABLE, _state(-0.314, 0.628, -0.314, -0.314, [-3.0, -6.0, -3.0, -6.0, -3.0]),
    _state(-0.628, 0.0, -0.942, -0.314, [-6.0, -9.0, -6.0, -12.0, -9.0])]


@pytest.mark.parametrize("condition_id", sorted(REGRESSION))
def test_regression_conditions_are_stable_where_viable_plans_exist(condition_id):
    state, durations = REGRESSION[condition_id]
    settings = ISSUE_SETTINGS.model_copy(update={"step_duration": durations})
    outcome = label_state(settings, np.array(state, dtype=float))
    assert outcome.status == "stable", outcome.reason
    assert (outcome.reason, outcome.certificate_attempt) == ("certificate", 1)
    assert durations[0] - 1e-6 <= outcome.plan.T1 <= durations[1] + 1e-6


@pytest.fixture(scope="module")
def problem():
    return cached_problem(PSVParams())


@pytest.fixture(scope="module")
def outcomes(problem):
    return [solve_psv(problem, s1) for s1 in GRID_STATES]


def test_every_stable_outcome_is_a_recheckable_certificate(problem, outcomes):
    settings = problem.settings
    stable = [(s1, o) for s1, o in zip(GRID_STATES, outcomes, strict=True)
              if o.status == "stable"]
    assert stable, "the fixed states include clearly viable ones"
    for s1, outcome in stable:
        assert outcome.reason == "certificate"
        assert 1 <= outcome.certificate_attempt <= outcome.attempts
        assert outcome.plan.margin < 0
        assert outcome.cause is None
        assert max(outcome.plan.violation_step1, outcome.plan.violation_step2) <= \
            settings.violation_tolerance
        assert outcome.plan.constraint_violation <= (settings.constraint_tolerance
                                                + settings.violation_tolerance)
        assert outcome.plan.resimulation_error <= settings.max_resimulation_error
        # a reader re-checks the stored plan without the solver
        w = problem.pack(outcome.solution)
        recheck = check_plan(problem, s1, w)
        assert recheck.is_certificate(settings)
        assert recheck.margin == pytest.approx(outcome.plan.margin, abs=1e-12)
        assert resimulate_step(problem.model, outcome.solution) == pytest.approx(
            outcome.plan.resimulation_error, abs=1e-12)
        # the slacks do not enter the check: it sets them to zero itself
        padded = {**outcome.solution, "violation1": np.array([0.5]),
                  "violation2": np.array([0.5]), "margin_slack": np.array([0.5])}
        assert constraint_violation(problem, s1, problem.pack(padded)) == pytest.approx(
            (outcome.plan.constraint_violation_step1, outcome.plan.constraint_violation_step2),
            abs=1e-12)
        _physically_plausible(problem, outcome)


def _physically_plausible(problem, outcome) -> None:
    """Independent checks of a certificate's plan with the model alone (no NLP rows)."""
    settings, model, sol = problem.settings, problem.model, outcome.solution
    tolerance = settings.constraint_tolerance + settings.violation_tolerance
    for k in (1, 2):
        duration = float(sol[f"T{k}"][0])
        assert settings.step_duration[0] - 1e-9 <= duration <= settings.step_duration[1] + 1e-9
        assert np.abs(sol[f"u{k}"]).max() <= RABBIT.u_max + 1e-9
        assert np.abs(sol[f"dq{k}"]).max() <= settings.max_angular_velocity + 1e-9
        com_heights = [float(model.com(q, dq)[1]) for q, dq in zip(
            sol[f"q{k}"].T[1:], sol[f"dq{k}"].T[1:], strict=True)]
        assert min(com_heights) >= settings.min_com_height - tolerance
        trunk = sol[f"q{k}"][2, 1:]
        assert trunk.min() >= settings.trunk_range[0] - tolerance
        assert trunk.max() <= settings.trunk_range[1] + tolerance
        foot = np.asarray(model.swing_foot(sol[f"q{k}"][:, -1], sol[f"dq{k}"][:, -1])).ravel()
        assert abs(foot[1]) <= tolerance
        assert settings.min_step_length - tolerance <= foot[0] <= (settings.max_step_length
                                                                   + tolerance)


def test_the_check_scales_the_fall_slack_back_to_its_units(problem):
    """A plan that needs step 1's fall slack violates the rows of step 1 by σ₁ in σ₁'s own
    units: an active contact row (relaxed by σ·m·g) or a posture row (σ·1 m) both read as
    σ₁; such a state's cause is ``step1``."""
    outcome = solve_psv(problem, UNVIABLE)
    assert (outcome.status, outcome.cause) == ("unstable", "step1")
    assert outcome.plan.violation_step1 > 1e-3
    assert outcome.plan.constraint_violation_step1 == pytest.approx(
        outcome.plan.violation_step1, rel=1e-3)


def test_a_tampered_plan_is_no_certificate(problem, outcomes):
    outcome = next(o for o in outcomes if o.status == "stable")
    s1 = GRID_STATES[outcomes.index(outcome)]
    tampered = {name: value.copy() for name, value in outcome.solution.items()}
    tampered["q1"][1, 4] += 0.05  # one knee angle off its dynamics by 0.05 rad
    w = problem.pack(tampered)
    assert constraint_violation(problem, s1, w)[0] > 1e-3
    assert not check_plan(problem, s1, w).is_certificate(problem.settings)
    # a NaN anywhere is a violation, not a row to skip
    broken = {name: value.copy() for name, value in outcome.solution.items()}
    broken["u1"][0, 3] = np.nan
    assert constraint_violation(problem, s1, problem.pack(broken))[0] == np.inf


def test_the_resimulation_check_decides(outcomes):
    """With an impossible re-simulation bound no certificate survives: the condition that
    was stable becomes 'failed' (a slack-free plan that does not re-simulate, even on the
    finer meshes), never stable."""
    strict = PSVParams(max_resimulation_error=1e-9, initial_guess_fractions=(0.5,))
    outcome = label_state(strict, VIABLE)
    assert outcome.status == "failed"
    assert "re-simulation" in outcome.reason
    # the start's plan is unresolved: it is followed onto the finer meshes (until a solve
    # there does not converge), and the outcome names the mesh of the plan it reports
    assert 2 <= outcome.attempts <= 1 + len(strict.refinement_intervals)
    mesh = outcome.solution["q1"].shape[1] - 1
    assert mesh in (strict.intervals_per_step, *strict.refinement_intervals)
    assert outcome.reason.endswith(f"{mesh} intervals") == (mesh != strict.intervals_per_step)


def test_a_state_outside_the_variable_bounds_is_unstable_without_a_search():
    # joint speeds of 25 rad/s, above the 20 rad/s bound of every node including the first,
    # which is S1: no plan exists with any slack (the slacks relax no variable bound)
    state = _state(-0.314, 0.314, 0.0, 0.0, [-25.0] * 5)
    settings = PSVParams()
    outcome = solve_psv(cached_problem(settings), state)
    assert (outcome.label, outcome.cause) == (0, "step1")
    assert outcome.reason == "S1 violates the joint speed bound of 20 rad/s"
    assert outcome.attempts == 0 and outcome.iterations == 0
    assert bound_violated_by_s1(settings, _state(0.0, 0.314, 0.0, 0.0, [-20.0] * 5)) is None
    assert "speed" in bound_violated_by_s1(settings, _state(0.0, 0.314, 0, 0, [0, 0, 20.01, 0, 0]))
    assert "angle" in bound_violated_by_s1(settings, np.r_[0.0, 3.2, 0, 0, 0, [0.0] * 5])


def test_starts_span_the_duration_bounds():
    settings = PSVParams(step_duration=(0.2, 0.4), initial_guess_fractions=(0.5, 0.0, 1.0))
    np.testing.assert_allclose(start_durations(settings), [(0.3, 0.3), (0.2, 0.2), (0.4, 0.4)])
    with pytest.raises(ValueError, match="initial_guess_fractions"):
        PSVParams(initial_guess_fractions=(1.5,))


def test_a_certificate_resampled_onto_a_finer_mesh_certifies_there(problem, outcomes):
    outcome = next(o for o in outcomes if o.status == "stable")
    s1 = GRID_STATES[outcomes.index(outcome)]
    # resampled onto its own mesh, the plan is itself (up to the Simpson defects IPOPT left,
    # which the last node of each interval carries)
    same = resampled_guess(problem, outcome.solution)
    np.testing.assert_allclose(same, problem.pack(outcome.solution),
                               atol=problem.settings.constraint_tolerance)
    fine = cached_problem(problem.settings.model_copy(
        update={"intervals_per_step": 24, "refinement_intervals": ()}))
    refined = solve_psv(fine, s1, [resampled_guess(fine, outcome.solution)])
    cold = solve_psv(fine, s1, initial_guesses(fine, s1)[:1])
    assert refined.status == "stable"
    assert refined.iterations < cold.iterations  # a warm start, not a fresh one
    assert abs(refined.plan.T1 - outcome.plan.T1) < 0.02


def test_one_parameter_drives_the_duration_bound_and_the_filter_unless_it_has_its_own():
    """psv.step_duration[0] is both the NLP's lower bound on T1, T2 and Δt_min of d_N, unless
    dataset.filters.capture_step_time gives the point-mass filter its own Δt_min."""
    assert "min_step_time" not in FilterParams.model_fields
    assert "max_step_length" not in FilterParams.model_fields
    com = np.array([[0.05, 0.26, 0.9, 0.0]])
    ratios = {}
    for t_min in (0.15, 0.25):
        settings = PSVParams(step_duration=(t_min, 0.45), initial_guess_fractions=(0.5,))
        ratios[t_min] = capture_ratio(com, FilterParams(), settings, RABBIT.g)[0]
        problem = cached_problem(settings)
        lower = problem.unpack(problem.lbw)
        assert lower["T1"][0] == lower["T2"][0] == t_min
    # a longer minimum step time shrinks d_N: the same state is less capturable
    assert ratios[0.25] > ratios[0.15]
    own = FilterParams(capture_step_time=0.15)
    longer = PSVParams(step_duration=(0.25, 0.45))
    assert capture_ratio(com, own, longer, RABBIT.g)[0] == ratios[0.15]


def test_fast_resimulation_matches_a_plain_rk4(problem, outcomes):
    outcome = next(o for o in outcomes if o.status == "stable")
    sol = outcome.solution
    model = build_model()
    short = {**sol, "T1": np.array([0.02]), "q1": sol["q1"], "dq1": sol["dq1"]}
    dt = 1e-4
    from step_viability.psv.trajectory import interpolate_step, sample_times, torque_profile

    times = sample_times(0.02)
    x = np.concatenate([sol["q1"][:, 0], sol["dq1"][:, 0]])
    plan = interpolate_step(short, times)["q"]
    worst, t = 0.0, 0.0

    def f(time_, state):
        u = torque_profile(short, np.array([time_]))[:, 0]
        return np.concatenate([state[N_Q:], forward_dynamics(model, state[:N_Q], state[N_Q:], u)])

    for i in range(1, len(times)):
        for _ in range(10):
            k1 = f(t, x)
            k2 = f(t + dt / 2, x + dt / 2 * k1)
            k3 = f(t + dt / 2, x + dt / 2 * k2)
            k4 = f(t + dt, x + dt * k3)
            x = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            t += dt
        worst = max(worst, float(np.max(np.abs(x[:N_Q] - plan[:, i]))))
    assert resimulate_step(model, short) == pytest.approx(worst, rel=1e-9, abs=1e-12)


def _cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "step_viability.psv", *args],
                          capture_output=True, text=True)


def _params_file(tmp_path: Path, warm_start_library: int | None, coarse: bool = False) -> Path:
    """params.yaml with ``warm_start_library``; ``coarse``: with the tests' meshes and step
    times (6 intervals, refined to 12, steps from 0.15 s: tests/conftest.py), so that a
    command-line process builds two small problems instead of the three default ones
    (≈ 19 s)."""
    params = yaml.safe_load(Path("params.yaml").read_text())
    params["psv"] |= {**(TINY_OVERRIDES["psv"] if coarse else {}),
                      "warm_start_library": warm_start_library}
    if coarse:
        params["champion"] |= TINY_OVERRIDES["champion"]  # admits the 0.15 s steps
    path = tmp_path / "params.yaml"
    path.write_text(yaml.safe_dump(params, sort_keys=False))
    return path


def test_command_line_labels_one_state_with_its_certificate(tmp_path):
    params = _params_file(tmp_path, None)
    out = _cli(*map(str, VIABLE), "--json", "--params", str(params))
    assert out.returncode == 0, out.stderr
    record = json.loads(out.stdout)
    assert record["status"] == "stable" and record["label"] == 1
    assert record["margin"] < 0 and record["resimulation_error"] <= 0.05
    assert record["certificate_attempt"] >= 1
    assert record["S1"]["dQ5"] == -1.0
    text = _cli(*map(str, VIABLE), "--params", str(params))
    assert "certificate_attempt" in text.stdout and "stable" in text.stdout


def test_command_line_searches_from_the_library_as_the_label_stage_does(tmp_path):
    """With psv.warm_start_library set, the command line needs the library file (exit 2
    naming it), and with it labels as ``label_state`` does with that library."""
    from step_viability.dataset.labelling import library_for
    from step_viability.dataset.schema import INITIAL_STATE_COLUMNS, LIBRARY_SCHEMA
    from step_viability.psv.search import label_state
    from step_viability.workspace import write_table

    params = _params_file(tmp_path, 1, coarse=True)
    missing = _cli(*map(str, VIABLE), "--params", str(params), "--library",
                   str(tmp_path / "none.parquet"))
    assert missing.returncode == 2 and "psv.warm_start_library" in missing.stderr
    settings = load_params(params).psv
    library_state = VIABLE + np.array([0.0] * 5 + [0.5] * 5)
    plan = cached_problem(settings).pack(solve_psv(cached_problem(settings),
                                                   library_state).solution)
    row = {"condition_id": 1, **dict(zip(INITIAL_STATE_COLUMNS, library_state, strict=True)),
           "status": "stable", "plan": plan.tolist(), "error": None}
    path = tmp_path / "library.parquet"
    write_table(pa.Table.from_pylist([row], LIBRARY_SCHEMA), path)
    out = _cli(*map(str, VIABLE), "--json", "--params", str(params), "--library", str(path))
    assert out.returncode == 0, out.stderr
    expected = label_state(settings, VIABLE, library=library_for(settings, path))
    assert json.loads(out.stdout)["iterations"] == expected.iterations
    assert expected.iterations != label_state(settings.model_copy(
        update={"warm_start_library": None}), VIABLE).iterations


def test_command_line_cold_labels_without_a_library_file(tmp_path):
    """``--cold`` labels from a directory with no data/ (a fresh clone), with the cold
    search, even when params.yaml asks for a library; as ``label_state`` does with
    ``cold_search`` of the settings (on the tests' coarse mesh this state's cold search
    ends ``failed``: the outcome, whatever it is, must be the same)."""
    params = _params_file(tmp_path, 1, coarse=True)
    out = subprocess.run([sys.executable, "-m", "step_viability.psv", *map(str, VIABLE),
                          "--json", "--cold", "--params", str(params)],
                         capture_output=True, text=True, cwd=tmp_path)
    assert out.returncode == 0, out.stderr
    record = json.loads(out.stdout)
    expected = label_state(cold_search(load_params(params).psv), VIABLE)
    assert record["search"] == "cold" and not (tmp_path / "data").exists()
    assert (record["status"], record["iterations"]) == (expected.status, expected.iterations)
    both = _cli(*map(str, VIABLE), "--cold", "--library", "x.parquet", "--params", str(params))
    assert both.returncode == 2 and "--cold" in both.stderr


@pytest.mark.parametrize(("args", "message"), [
    (("0.1",) * 9, "expects 10 numbers: Q1 Q2 Q3 Q4 Q5 dQ1 dQ2 dQ3 dQ4 dQ5; got 9"),
    (("0.1",) * 11, "expects 10 numbers: Q1 Q2 Q3 Q4 Q5 dQ1 dQ2 dQ3 dQ4 dQ5; got 11"),
    ((), "expects 10 numbers"),
    (("0.1",) * 9 + ("nan",), "dQ5: not a finite number: 'nan'"),
    (("a",) + ("0.1",) * 9, "Q1: not a number: 'a'"),
])
def test_command_line_rejects_bad_states(args, message):
    out = _cli(*args)
    assert out.returncode == 2
    assert message in out.stderr and "required" not in out.stderr
    assert "Traceback" not in out.stderr


# --- the search's control flow, with the solver replaced by a script of attempts -------------

def _scripted(monkeypatch, script: list[tuple[str, dict | None]]):
    """Replace ``_attempt``: the k-th call returns the k-th (problem name, check) of
    ``script``; returns the list of problem names the search solved on."""

    calls: list[str] = []
    iterator = iter(script)

    def fake(problem, s1, w0, bounds=None):
        calls.append(problem.name)
        _, figures = next(iterator)
        if figures is None:
            return search._Attempt("Maximum_Iterations_Exceeded", 100)
        if figures == "infeasible":
            return search._Attempt(search.INFEASIBLE, 50)
        check = search.PlanCheck(**({"margin": -0.01, "d_cp_reference": 0.1, "d_cp_S3": 0.09,
                                    "violation_step1": 0.0, "violation_step2": 0.0,
                                    "constraint_violation_step1": 0.0,
                                    "constraint_violation_step2": 0.0,
                                    "resimulation_error": 0.01, "cost": 1.0, "T1": 0.3,
                                    "T2": 0.3} | figures))
        return search._Attempt("Solve_Succeeded", 10, check, np.zeros(3))

    monkeypatch.setattr(search, "_attempt", fake)
    monkeypatch.setattr(search, "resampled_guess", lambda problem, solution: np.zeros(3))
    for phase in ("step1_alone", "step1_held"):  # the fake solver ignores the bounds
        monkeypatch.setattr(search, phase, lambda problem, w: None)
    monkeypatch.setattr(search, "step1_slack_free", lambda problem: None)
    monkeypatch.setattr(search, "_phase2_start", lambda problem, s1, w: np.zeros(3))
    monkeypatch.setattr(search, "_step2_starts", lambda problem, s1, plan: [np.zeros(3)] * 3)
    if search.elastic_guess is elastic_guess:  # unless the test watches the restarts itself
        monkeypatch.setattr(search, "elastic_guess", lambda problem, s1, w: np.zeros(3))
    return calls


class _Problem:
    def __init__(self, name: str, intervals: int):
        self.name = name
        self.settings = PSVParams(intervals_per_step=intervals, refinement_intervals=())

    def unpack(self, w):
        return {"q1": np.zeros((5, self.settings.intervals_per_step + 1))}


COARSE, FINE = _Problem("coarse", 12), _Problem("fine", 24)
UNRESOLVED = {"resimulation_error": 0.5}
# a step 1 that needs its slack (not re-simulated), and an executable step 1 whose step 2
# needs the slack
FALLS1 = {"constraint_violation_step1": 0.05, "violation_step1": 0.05,
          "resimulation_error": float("nan")}
FALLS = {"constraint_violation_step2": 0.05, "violation_step2": 0.05}
NO_GAIN = {"margin": 0.02}


def test_an_unresolved_plan_is_refined_even_after_a_better_ranked_failure(monkeypatch):
    calls = _scripted(monkeypatch, [("coarse", NO_GAIN), ("coarse", UNRESOLVED),
                                    ("fine", {})])
    outcome = solve_psv(COARSE, S1_ANY, [np.zeros(3)] * 3, [FINE])
    assert calls == ["coarse", "coarse", "fine"]
    assert outcome.status == "stable" and outcome.certificate_attempt == 3
    assert outcome.reason == "certificate on the refined mesh of 24 intervals"
    assert outcome.iterations == 30 and outcome.attempts == 3


def test_a_plan_resolved_as_a_fall_on_the_finer_mesh_lets_the_search_go_on(monkeypatch):
    calls = _scripted(monkeypatch, [("coarse", UNRESOLVED), ("fine", FALLS),
                                    ("coarse", {})])
    outcome = solve_psv(COARSE, S1_ANY, [np.zeros(3)] * 2, [FINE])
    assert calls == ["coarse", "fine", "coarse"]
    assert outcome.status == "stable" and outcome.certificate_attempt == 3


def test_unresolved_everywhere_is_failed_and_falls_everywhere_unstable(monkeypatch):
    _scripted(monkeypatch, [("coarse", UNRESOLVED), ("fine", UNRESOLVED)])
    outcome = solve_psv(COARSE, S1_ANY, [np.zeros(3)], [FINE])
    assert outcome.status == "failed" and "24 intervals" in outcome.reason
    _scripted(monkeypatch, [("coarse", FALLS), ("coarse", NO_GAIN)])
    outcome = solve_psv(COARSE, S1_ANY, [np.zeros(3)] * 2, [FINE])
    assert (outcome.status, outcome.cause) == ("unstable", "capture_point")  # the better plan
    assert outcome.reason == "step 1 and step 2 within the bounds, margin >= 0"
    assert outcome.attempts == 2 and outcome.certificate_attempt is None


def test_every_unstable_outcome_gets_the_cause_of_its_phases(monkeypatch):
    """The three causes, each from its branch of the two-phase search: a best plan whose
    step 1 is executable is classified as it stands (``step2``: step 2 needs its slack;
    ``capture_point``: both within the bounds, margin ≥ 0); otherwise phase 1 (step 1
    alone) decides ``step1`` when step 1 needs its slack at its least, and from an
    executable step 1 phase 2 (σ₁ held at 0) decides ``step2``, ``capture_point`` or
    ``stable``; when phase 2 keeps no executable step 1, the step-2 search from phase 1's
    step 1 does (``failed`` when none of its starts converged)."""
    def run(entries):
        calls = _scripted(monkeypatch, entries)
        return calls, solve_psv(COARSE, S1_ANY, [np.zeros(3)], [])

    calls, outcome = run([("", FALLS)])
    assert (outcome.status, outcome.cause, len(calls)) == ("unstable", "step2", 1)
    calls, outcome = run([("", NO_GAIN)])
    assert (outcome.status, outcome.cause, len(calls)) == ("unstable", "capture_point", 1)
    calls, outcome = run([("", FALLS1), ("", FALLS1)])          # phase 1: σ₁ > 0 stays
    assert (outcome.status, outcome.cause, len(calls)) == ("unstable", "step1", 2)
    assert outcome.plan.violation_step1 == 0.05
    calls, outcome = run([("", FALLS1), ("", FALLS), ("", FALLS)])  # phase 1 executable
    assert (outcome.status, outcome.cause, len(calls)) == ("unstable", "step2", 3)
    calls, outcome = run([("", FALLS1), ("", FALLS), ("", NO_GAIN)])
    assert (outcome.status, outcome.cause) == ("unstable", "capture_point")
    calls, outcome = run([("", FALLS1), ("", FALLS), ("", {})])  # phase 2 certifies
    assert (outcome.status, outcome.cause, outcome.certificate_attempt) == ("stable", None, 3)
    # phase 2 keeps no executable step 1: step 2 is searched from phase 1's step 1, held
    calls, outcome = run([("", FALLS1), ("", FALLS), ("", FALLS1), ("", FALLS), ("", FALLS),
                          ("", FALLS)])
    assert (outcome.status, outcome.cause, len(calls)) == ("unstable", "step2", 6)
    assert outcome.reason == "executable step 1, step 2 needs the fall slack"
    assert outcome.plan.constraint_violation_step1 == 0.0
    calls, outcome = run([("", FALLS1), ("", FALLS), (None, None), ("", FALLS), ("", {})])
    assert (outcome.status, outcome.certificate_attempt, len(calls)) == ("stable", 5, 5)
    # ... every step-2 start (and the elastic restart) proven infeasible: step2, a proof
    calls, outcome = run([("", FALLS1), ("", FALLS), ("", None), *[("", "infeasible")] * 4])
    assert (outcome.status, outcome.cause, len(calls)) == ("unstable", "step2", 7)
    assert outcome.reason == "executable step 1, every step-2 start from it proven infeasible"
    # ... no step-2 start converged: a search that did not finish is no label
    calls, outcome = run([("", FALLS1), ("", FALLS), ("", None), *[("", None)] * 4])
    assert (outcome.status, outcome.cause, len(calls)) == ("failed", None, 7)
    assert outcome.reason == "executable step 1, no step-2 start from it converged"
    # a slack-free step 1 that never re-simulates is no label
    calls, outcome = run([("", FALLS1), ("", {"resimulation_error": 0.5, **FALLS})])
    assert outcome.status == "failed" and outcome.cause is None
    # every start proven infeasible: step1
    calls, outcome = run([("", "infeasible")])
    assert (outcome.status, outcome.cause) == ("unstable", "step1")


def test_the_phases_relax_and_hold_the_rows_of_each_step(problem):
    """Phase 1 frees the rows of step 2 and the margin row and holds step 2's variables
    (σ₂ and s_m at 0); phase 2 holds step 1 (σ₁ at 0) or only bounds σ₁ at 0: the row and
    variable tags of the transcription, read as data."""
    w = initial_guesses(problem, VIABLE)[0]
    alone = search.step1_alone(problem, w)
    step1_rows, step2_rows = problem.row_step == 1, problem.row_step == 2
    assert step1_rows.sum() > 100 and step2_rows.sum() > 100
    assert np.isneginf(alone.lbg[step2_rows | problem.margin_row]).all()
    np.testing.assert_array_equal(alone.lbg[step1_rows], problem.lbg[step1_rows])
    held2 = problem.variable_step != 1
    np.testing.assert_array_equal(alone.lbw[held2], alone.ubw[held2])
    sigma2 = problem.blocks["violation2"][0]
    assert alone.ubw[sigma2] == 0.0
    held = search.step1_held(problem, w)
    assert np.isneginf(held.lbg[step1_rows]).all()
    held1 = problem.variable_step == 1
    np.testing.assert_array_equal(held.lbw[held1], held.ubw[held1])
    assert held.ubw[problem.blocks["violation1"][0]] == 0.0
    assert search.step1_slack_free(problem).ubw[problem.blocks["violation1"][0]] == 0.0


def test_a_refinement_that_does_not_converge_keeps_the_coarse_plan(monkeypatch):
    _scripted(monkeypatch, [("coarse", UNRESOLVED), ("fine", None)])
    outcome = solve_psv(COARSE, S1_ANY, [np.zeros(3)], [FINE])
    assert outcome.status == "failed" and outcome.attempts == 2 and outcome.iterations == 110
    assert outcome.reason == "slack-free plan fails the re-simulation check"


# a uniform pool state whose every step 1 keeps the bounds but no step 2 does (0.15 s steps)
STEP2_STATE = np.array([-0.942, 0.0, 0.0, -0.628, -0.6777786806472401,
                        -3.0, -3.0, -3.0, -3.0, -15.0])


def test_a_step2_label_stores_a_step1_within_every_posture_bound_at_the_nodes():
    """The stored step of a ``step2`` label is an executable step 1: its nodes keep every
    posture row of the PSV (``psv.domain``) within the certificate's tolerance, and it
    re-simulates; its failure is not in its series."""
    import casadi as ca

    from step_viability.psv.domain import posture, posture_bounds

    settings = cold_search(PSVParams())
    outcome = label_state(settings, STEP2_STATE)
    assert (outcome.status, outcome.cause) == ("unstable", "step2")
    assert outcome.plan.violation_step1 <= settings.violation_tolerance
    assert outcome.plan.resimulation_error <= settings.max_resimulation_error
    q = ca.SX.sym("q", N_Q)
    rows = ca.Function("posture", [q], [ca.vertcat(*posture(build_model(), q, ca.SX.zeros(N_Q)))])
    nodes = outcome.solution["q1"][:, 1:]  # node 0 is S1
    values = np.asarray(rows.map(nodes.shape[1])(ca.DM(nodes))).T
    lo, hi = posture_bounds(settings)
    tolerance = settings.constraint_tolerance + settings.violation_tolerance
    assert np.all(values >= lo - tolerance) and np.all(values <= hi + tolerance)


def test_the_deep_lean_state_is_a_step1_fall_with_or_without_the_elastic_restart():
    """With one slack for both steps no default start converged on the deep-lean state, and
    only the elastic restart concluded; with a slack per step a default start converges and
    the state is a ``step1`` fall either way (the restart itself: the scripted tests)."""
    settings = cold_search(load_params("params.yaml").psv)
    for restart in (True, False):
        outcome = label_state(settings.model_copy(update={"elastic_restart": restart}),
                              UNVIABLE_TRUNK)
        assert (outcome.status, outcome.cause) == ("unstable", "step1")
        assert outcome.plan.violation_step1 > 0.1


def test_the_elastic_restart_runs_only_when_no_start_converged(monkeypatch):

    restarted = []
    monkeypatch.setattr(search, "elastic_guess",
                        lambda problem, s1, w: restarted.append(w) or np.ones(3))
    # no start converged: the restart from the first start is tried and decides
    calls = _scripted(monkeypatch, [("coarse", None), ("coarse", None), ("coarse", FALLS)])
    outcome = solve_psv(COARSE, S1_ANY, [np.zeros(3), np.full(3, 2.0)], [FINE])
    assert calls == ["coarse"] * 3 and len(restarted) == 1
    np.testing.assert_array_equal(restarted[0], np.zeros(3))
    assert outcome.status == "unstable" and outcome.attempts == 3
    assert outcome.iterations == 210
    # a restart that certifies: stable, found by the restart
    restarted.clear()
    _scripted(monkeypatch, [("coarse", None), ("coarse", {})])
    outcome = solve_psv(COARSE, S1_ANY, [np.zeros(3)], [FINE])
    assert outcome.status == "stable" and outcome.certificate_attempt == 2
    # every start proved infeasibility: a conclusion, no restart; one did not: restart
    restarted.clear()
    _scripted(monkeypatch, [("coarse", "infeasible"), ("coarse", "infeasible")])
    outcome = solve_psv(COARSE, S1_ANY, [np.zeros(3)] * 2, [FINE])
    assert not restarted
    assert (outcome.status, outcome.reason) == ("unstable", "every start proven infeasible")
    _scripted(monkeypatch, [("coarse", "infeasible"), ("coarse", None), ("coarse", "infeasible")])
    outcome = solve_psv(COARSE, S1_ANY, [np.zeros(3)] * 2, [FINE])
    assert len(restarted) == 1 and outcome.attempts == 3
    assert (outcome.status, outcome.reason) == ("failed", "no start converged")
    restarted.clear()
    # one start converged (to a fall): no restart, the fall decides
    restarted.clear()
    _scripted(monkeypatch, [("coarse", None), ("coarse", FALLS)])
    outcome = solve_psv(COARSE, S1_ANY, [np.zeros(3)] * 2, [FINE])
    assert not restarted and outcome.status == "unstable" and outcome.attempts == 2
    # switched off: no conclusion
    _scripted(monkeypatch, [("coarse", None)])
    off = _Problem("coarse", 12)
    off.settings = off.settings.model_copy(update={"elastic_restart": False})
    outcome = solve_psv(off, S1_ANY, [np.zeros(3)], [FINE])
    assert not restarted and outcome.status == "failed" and outcome.attempts == 1


def test_a_library_start_replaces_the_first_and_the_cold_one_follows_a_failure(monkeypatch):
    """With a library, the first start is the library's plan (the cold first start is not
    tried when the search concludes); when the search would end failed, the cold first start
    follows as a last attempt and may conclude, with the reason saying so."""
    from step_viability.psv.library import PlanLibrary

    cold = [np.zeros(3), np.full(3, 2.0), np.full(3, 3.0)]
    monkeypatch.setattr(search, "initial_guesses", lambda problem, s1: list(cold))
    monkeypatch.setattr(search, "elastic_guess", lambda problem, s1, w: np.full(3, 9.0))
    library = PlanLibrary(states=S1_ANY[None, :], plans=np.full((1, 3), 7.0),
                          scale=np.ones(10))
    seen: list[float] = []

    def script(entries: list) -> None:
        """The scripted attempts, recording the first value of every start tried."""
        _scripted(monkeypatch, entries)
        fake = search._attempt
        monkeypatch.setattr(search, "_attempt",
                            lambda problem, s1, w0, bounds=None: seen.append(float(w0[0]))
                            or fake(problem, s1, w0))

    script([("coarse", {})])
    outcome = solve_psv(COARSE, S1_ANY, refined=[FINE], library=library)
    assert seen == [7.0] and outcome.status == "stable" and outcome.certificate_attempt == 1
    # nothing converges from the library start, starts 2, 3 and the elastic restart: the
    # cold first start comes last and decides
    seen.clear()
    script([("coarse", None)] * 4 + [("coarse", FALLS)])
    outcome = solve_psv(COARSE, S1_ANY, refined=[FINE], library=library)
    assert seen == [7.0, 2.0, 3.0, 9.0, 0.0]
    assert outcome.status == "unstable" and outcome.attempts == 5
    assert outcome.reason.endswith("(no conclusion from the library's start: the cold first "
                                   "start followed)")
    # nor from the cold first start: its elastic restart (from the cold start) decides
    seen.clear()
    restarts: list[float] = []
    monkeypatch.setattr(search, "elastic_guess",
                        lambda problem, s1, w: restarts.append(float(w[0])) or np.full(3, 9.0))
    script([("coarse", None)] * 5 + [("coarse", FALLS)])
    outcome = solve_psv(COARSE, S1_ANY, refined=[FINE], library=library)
    assert seen == [7.0, 2.0, 3.0, 9.0, 0.0, 9.0] and restarts == [7.0, 0.0]
    assert outcome.status == "unstable" and outcome.attempts == 6
    assert outcome.reason.endswith("the cold first start and its elastic restart followed)")
    # a conclusion without it: the cold first start is never tried
    seen.clear()
    script([("coarse", FALLS), ("coarse", FALLS), ("coarse", FALLS)])
    outcome = solve_psv(COARSE, S1_ANY, refined=[FINE], library=library)
    assert seen == [7.0, 2.0, 3.0] and outcome.status == "unstable"
    # and without a library no fallback: failed
    _scripted(monkeypatch, [("coarse", None)] * 4)
    assert solve_psv(COARSE, S1_ANY, refined=[FINE]).status == "failed"


def test_the_library_start_alone_is_solved_with_the_warm_start_limit(monkeypatch):
    """``warm`` (the NLP with IPOPT's limit at ``warm_start_max_iter``) solves the library's
    start and nothing else: not the other starts, the elastic restarts, the cold first start
    that follows a failure or the refinements; a certificate from it is on the default
    mesh; without a library start it is never used."""
    from step_viability.psv.library import PlanLibrary

    monkeypatch.setattr(search, "initial_guesses", lambda problem, s1: [np.zeros(3)] * 3)
    monkeypatch.setattr(search, "elastic_guess", lambda problem, s1, w: np.full(3, 9.0))
    library = PlanLibrary(states=S1_ANY[None, :], plans=np.full((1, 3), 7.0),
                          scale=np.ones(10))
    warm = _Problem("warm", 12)

    def run_search(entries: list, with_library: bool = True) -> tuple[list[str], object]:
        calls = _scripted(monkeypatch, entries)
        return calls, solve_psv(COARSE, S1_ANY, refined=[FINE], warm=warm,
                                library=library if with_library else None)

    calls, outcome = run_search([("", {})])
    assert calls == ["warm"] and outcome.reason == "certificate"
    calls, outcome = run_search([("", None)] * 5 + [("", FALLS)])
    assert calls == ["warm"] + ["coarse"] * 5 and outcome.status == "unstable"
    calls, outcome = run_search([("", UNRESOLVED), ("", {})])
    assert calls == ["warm", "fine"]
    assert outcome.reason == "certificate on the refined mesh of 24 intervals"
    calls, outcome = run_search([("", {})], with_library=False)
    assert calls == ["coarse"]


# leaning 57° back: the trunk row that the fall slack relaxes as q3 − σ ≤ 45° is violated
LEANING_BACK = _state(-0.314, 0.314, 1.0, 0.0, [-1.0] * 5)


@pytest.mark.parametrize("s1", [UNVIABLE_TRUNK, LEANING_BACK], ids=["forward", "back"])
def test_the_elastic_guess_is_the_least_slack_that_satisfies_the_relaxed_rows(problem, s1):
    """σ₁ and s_m of :func:`elastic_guess` make every row they relax hold (rows relaxed as
    + σ and as − σ), and no smaller σ₁ does: the start lies on the boundary of the elastic
    problem's inequalities; σ₁ moves only rows of step 1."""

    w0 = initial_guesses(problem, s1)[0]
    w = elastic_guess(problem, s1, w0)
    sigma = float(problem.unpack(w)["violation1"][0])
    assert sigma > 0.2  # the trunk starts 0.21 rad (back) or 0.47 rad (forward) outside
    g_of = problem.solver.get_function("nlp_g")

    def excess(w_):
        rows = np.asarray(g_of(w_, s1)).ravel()
        return rows, np.maximum(problem.lbg - rows, rows - problem.ubg)

    values = problem.unpack(w)
    sigma_moves = excess(problem.pack(values | {"violation1": np.array([sigma + 1.0])}))[0] \
        - excess(w)[0]
    fall_rows = np.abs(sigma_moves) > 1e-12  # relaxed by + σ or by − σ
    assert fall_rows.sum() > 50 and sigma_moves.min() < 0 < sigma_moves.max()
    assert set(problem.row_step[fall_rows]) == {1}
    over = excess(w)[1]
    assert over[fall_rows].max() <= 1e-9
    margin_slack = float(values["margin_slack"][0])
    # other fields are the start's
    np.testing.assert_array_equal(without_slacks(problem, w),
                                  without_slacks(problem, w0))
    less = problem.pack(problem.unpack(w) | {"violation1": np.array([0.99 * sigma])})
    assert excess(less)[1][fall_rows].max() > 1e-6
    # the margin row (g = m + tol − s_m) holds, tightly when s_m > 0
    margin_row = np.abs(excess(problem.pack(values | {"margin_slack": np.array([
        margin_slack + 1.0])}))[0] - excess(w)[0] + 1.0) < 1e-9
    assert margin_row.sum() == 1 and over[margin_row].max() <= 1e-9
    less = problem.pack(values | {"margin_slack": np.array([0.99 * margin_slack])})
    assert (excess(less)[1][margin_row].max() > 0) == (margin_slack > 0)


def test_no_start_is_an_error():
    with pytest.raises(ValueError, match="at least one start"):
        solve_psv(COARSE, S1_ANY, [])


S1_ANY = np.zeros(10)


def test_the_conditions_stage_tracks_the_step_limits_the_filters_read():
    import inspect

    import yaml

    from step_viability.dataset import filters

    stage = yaml.safe_load(Path("dvc.yaml").read_text())["stages"]["conditions"]
    source = inspect.getsource(filters)
    read = {name for name in PSVParams.model_fields if f"psv.{name}" in source}
    assert read == {"min_com_height", "max_step_length", "step_duration"}
    assert {f"psv.{name}" for name in read} <= set(stage["params"])
