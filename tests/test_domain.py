"""The served classifier's domain (serving/domain.py): the physical bounds against the robot
model itself, the envelope's margin, the bounds a step breaks and how they are named, the
champion artifact that carries the domain, and the refusal of an artifact without one."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
from sklearn.ensemble import RandomForestClassifier

from step_viability.robot.model import build_model
from step_viability.robot.parameters import RABBIT, RobotParameters
from step_viability.serving.artifact import (
    MANIFEST_FILE,
    ChampionManifest,
    load_champion,
    load_classifier,
    save_champion,
)
from step_viability.serving.domain import (
    Envelope,
    ReachBound,
    SeriesBound,
    StepDomain,
    leg_reach,
    max_com_height,
    physical_bounds,
)

SERIES = ("Q3", "CoM_y", "PSW_x", "PSW_y")
COLUMNS = ("Q3__mean", "CoM_y__minimum")
# A robot with other proportions: the bounds follow the parameters, not RABBIT's numbers.
OTHER = RobotParameters(m=(0.4, 1.1, 2.5, 0.9, 0.3), l=(0.2, 0.25, 0.3, 0.22, 0.18),
                        c=(0.12, 0.1, 0.2, 0.07, 0.05))


def com_and_foot(robot: RobotParameters, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The model's whole-body CoM and swing-foot positions (rows of postures ``q``)."""
    model = build_model(robot)
    zeros = np.zeros(5)
    com = np.array([np.array(model.com(row, zeros)).ravel()[:2] for row in q])
    foot = np.array([np.array(model.swing_foot(row, zeros)).ravel()[:2] for row in q])
    return com, foot


@pytest.mark.parametrize("robot", [RABBIT, OTHER], ids=["RABBIT", "other"])
def test_physical_bounds_are_the_robot_models_extremes(robot: RobotParameters) -> None:
    """h_max is the model's CoM height with both legs straight, the trunk upright and the
    swing leg raised (q = 0, 0, 0, pi, pi), and no posture goes higher; R is the swing foot's
    distance with both legs straight in line, and no posture reaches farther."""
    q = np.random.default_rng(0).uniform(-np.pi, np.pi, (3000, 5))
    com, foot = com_and_foot(robot, np.vstack([q, [[0, 0, 0, np.pi, np.pi]],
                                               [[0, 0, 0, 0, 0]]]))
    h_max, reach = max_com_height(robot), leg_reach(robot)
    assert com[-2, 1] == pytest.approx(h_max, abs=1e-12)
    assert com[:, 1].max() <= h_max + 1e-12 and com[:-2, 1].max() > 0.9 * h_max
    assert com[-1, 1] < h_max  # standing with the swing leg down is lower
    assert np.hypot(*foot[-2]) == pytest.approx(reach, abs=1e-12)
    assert np.hypot(foot[:, 0], foot[:, 1]).max() <= reach + 1e-12
    bounds, reaches = physical_bounds(robot, SERIES)
    assert bounds == (SeriesBound("Q3", -math.pi, math.pi, "rad", "the angle range",
                                  "the angle range"),
                      SeriesBound("CoM_y", 0.0, h_max, "m", "the ground", "the robot's reach"))
    assert reaches == (ReachBound("PSW_x", "PSW_y", reach, "the legs' reach"),)


def test_rabbit_numbers_and_other_series() -> None:
    assert max_com_height(RABBIT) == pytest.approx(0.38987, abs=1e-5)
    assert leg_reach(RABBIT) == pytest.approx(0.6)
    bounds, reaches = physical_bounds(RABBIT, ("Q1", "Q5", "PSW_y", "dQ1"))
    assert [(b.series, b.low, b.high) for b in bounds] == [
        ("Q1", -math.pi, math.pi), ("Q5", -math.pi, math.pi), ("PSW_y", -0.6, 0.6)]
    assert reaches == ()


def domain(margin: float = 0.1) -> StepDomain:
    bounds, reaches = physical_bounds(RABBIT, SERIES)
    return StepDomain(SERIES, bounds, reaches, Envelope(COLUMNS, (-0.5, 0.2), (0.1, 0.3), margin))


def step(n: int = 200) -> np.ndarray:
    t = np.linspace(0.0, 1.0, n)
    return np.stack([-0.1 + 0.05 * t, 0.3 - 0.02 * t, 0.2 * t - 0.1, 0.03 * np.sin(np.pi * t)])


def test_envelope_margin_and_feature_violations() -> None:
    """low = min - margin (max - min), high = max + margin (max - min); closed; every column
    outside is named with its value and the envelope, in checking order."""
    d = domain(0.1)
    np.testing.assert_allclose(d.envelope.low, [-0.56, 0.19])
    np.testing.assert_allclose(d.envelope.high, [0.16, 0.31])
    assert d.feature_violations(np.array([-0.56, 0.31])) == []
    assert d.feature_violations(d.envelope.low.copy()) == []
    broken = d.feature_violations(np.array([0.2, 0.1]))
    first = d.first_envelope_bound
    assert [v.bound for v in broken] == [first + 1, first + 2]
    assert broken[0].message == "Q3__mean 0.2 above the training envelope [-0.56, 0.16]"
    assert broken[1].message == "CoM_y__minimum 0.1 below the training envelope [0.19, 0.31]"
    assert d.bound_names()[first + 1] == f"Q3__mean <= {float(d.envelope.high[0])!r}"
    envelope = Envelope.of(COLUMNS, [[1.0, np.nan], [3.0, 2.0], [2.0, 4.0]], 0.0)
    assert (envelope.minimum, envelope.maximum) == ((1.0, 2.0), (3.0, 4.0))
    with pytest.raises(ValueError, match="no training step defines"):
        Envelope.of(COLUMNS, [[1.0, np.nan]], 0.0)
    # a column constant in training: its width is floored, so a value equal to it up to
    # rounding (the C export's) is inside, a different value is not
    constant = Envelope(COLUMNS, (2.0, 0.0), (2.0, 0.0), 0.05)
    np.testing.assert_allclose(constant.width, [2e-6, 1e-6])
    assert constant.low[0] < 2.0 * (1 - 1e-12) and constant.high[0] > 2.0 * (1 + 1e-12)
    assert constant.high[0] < 2.001 and constant.low[1] == -5e-8


@pytest.mark.parametrize(("row", "sample", "bound", "message"), [
    (1, np.nextafter(max_com_height(RABBIT), 1.0), 3,
     "CoM_y max 0.3899 m above the robot's reach (0.3899 m)"),
    (1, -1e-9, 2, "CoM_y min -1e-09 m below the ground (0 m)"),
    (0, np.nextafter(np.pi, 4.0), 1, "Q3 max 3.142 rad above the angle range (3.142 rad)"),
    (0, -3.5, 0, "Q3 min -3.5 rad below the angle range (-3.142 rad)"),
    (2, 0.6000001, 4, "(PSW_x, PSW_y) 0.6 m from the stance foot, beyond the legs' reach (0.6 m)"),
])
def test_a_step_just_outside_one_physical_bound_names_it(row: int, sample: float, bound: int,
                                                         message: str) -> None:
    d = domain()
    x = step()
    assert d.series_violations(x) == []
    x[row, 17] = sample
    if row == 2:
        x[3, 17] = 0.0
    (violation,) = d.series_violations(x)
    assert (violation.bound, violation.value, violation.message) == (
        bound, pytest.approx(sample), message)
    assert d.bound_names()[bound].startswith(("Q3", "CoM_y", "PSW_x^2")[row])


def test_exactly_on_the_physical_bounds_is_inside_and_every_bound_is_listed() -> None:
    d = domain()
    x = step()
    x[1, :2] = (0.0, max_com_height(RABBIT))
    x[0, :2] = (-np.pi, np.pi)
    x[2:, 5] = (leg_reach(RABBIT), 0.0)
    assert d.series_violations(x) == []
    ones = np.ones((4, 200))
    assert [v.bound for v in d.series_violations(ones)] == [3, 4]
    assert [v.bound for v in d.series_violations(np.full((4, 200), -4.0))] == [0, 2, 4]


def test_the_domain_round_trips_through_json_and_checks_its_names() -> None:
    d = domain()
    assert StepDomain.from_json(json.loads(json.dumps(d.to_json()))) == d
    with pytest.raises(ValueError, match="not among"):
        StepDomain(("Q3",), d.bounds, (), Envelope(("Q3__mean",), (0.0,), (1.0,), 0.0))
    with pytest.raises(ValueError, match="margin"):
        Envelope(COLUMNS, (0.0, 0.0), (1.0, 1.0), -0.1)


def artifact(tmp_path: Path) -> Path:
    rng = np.random.default_rng(1)
    forest = RandomForestClassifier(n_estimators=3, random_state=0).fit(
        rng.normal(size=(40, 2)), rng.integers(0, 2, 40))
    entries = ({"name": "mean", "params": {}}, {"name": "minimum", "params": {}})
    manifest = ChampionManifest(candidate="statistical/top-mdi", family="statistical", method="mdi",
                        series=SERIES, entries=entries, columns=COLUMNS, threshold=0.3,
                        min_samples=150, max_samples=10_000, operating_point={"threshold": 0.3},
                        domain=domain(), fall_rule=None)
    save_champion(manifest, forest, tmp_path)
    return tmp_path


def test_the_artifact_carries_the_domain_and_an_old_one_is_refused(tmp_path: Path) -> None:
    directory = artifact(tmp_path / "champion")
    manifest, _ = load_champion(directory)
    assert manifest.domain == domain()
    classifier = load_classifier(directory)
    assert classifier.domain == domain()
    # a genuine step, a 5 m CoM and all four series at 1.0
    high = step()
    high[1] = 5.0
    inside, com, ones = classifier.answer([step(), high, np.ones((4, 200))])
    assert inside.in_domain and inside.domain == ""
    assert (com.in_domain, com.stable, com.p_stable) == (False, False, 0.0)
    assert com.domain == "CoM_y max 5 m above the robot's reach (0.3899 m)"
    assert not ones.in_domain and not ones.stable and "CoM_y max 1 m" in ones.domain
    with pytest.raises(ValueError, match="the domain is over"):
        dataclasses.replace(classifier, domain=dataclasses.replace(
            classifier.domain, envelope=Envelope(("x", "y"), (0, 0), (1, 1), 0.0)))

    old = json.loads((directory / MANIFEST_FILE).read_text())
    del old["domain"]
    (directory / MANIFEST_FILE).write_text(json.dumps(old))
    with pytest.raises(ValueError, match=r"champion: champion.json has no 'domain'.*rerun the "
                                         r"register stage"):
        load_classifier(directory)
