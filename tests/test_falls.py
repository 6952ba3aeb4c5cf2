"""The visible-fall rule (serving/falls.py): its formula on each bound (a crossing by more than
the tolerance is caught, by less is not), its order, the series it reads, the same terms as
the report's crossing score, the tolerance of certified plans that cross between their nodes,
the balanced set it is computed from, and its answer through the in-process classifier, the
artifact and the hook (the C export: tests/test_embedded.py; the registered pyfunc:
tests/test_serving.py; the real tiny pipeline: tests/test_dataset_pipeline.py)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from sklearn.ensemble import RandomForestClassifier

from step_viability.report.leakage import plan_exceedance
from step_viability.robot.parameters import RABBIT
from step_viability.serving.artifact import (
    MANIFEST_FILE,
    ChampionManifest,
    load_champion,
    load_classifier,
    save_champion,
)
from step_viability.serving.champion import certified_plans, fall_rule
from step_viability.serving.domain import Envelope, StepDomain, physical_bounds
from step_viability.serving.falls import (
    FALL_BOUNDS,
    Fall,
    FallRule,
    answered_fall,
    certified_rule,
    certified_tolerances,
    excesses,
    first_fall,
    visible_fall,
)

TRUNK = (-0.7853982, 0.7853982)
H_MIN = 0.231
SERIES = ("Q3", "CoM_y", "PSW_x", "PSW_y")
COLUMNS = ("Q3__mean", "CoM_y__minimum")
RULE = FallRule(TRUNK, H_MIN, 0.008, 0.002)


def plan(n: int = 300, q3_peak: float = 0.3, com_low: float = 0.3) -> dict[str, np.ndarray]:
    """A step of ``n`` samples: Q3 rising from -0.1 to ``q3_peak`` and back, CoM_y dipping
    from 0.33 to ``com_low`` mid-step, the swing foot forward and up."""
    t = np.linspace(0.0, 1.0, n)
    bump = np.sin(np.pi * t)
    return {"Q3": -0.1 + (q3_peak + 0.1) * bump, "CoM_y": 0.33 - (0.33 - com_low) * bump,
            "PSW_x": 0.2 * t - 0.1, "PSW_y": 0.03 * bump}


def between_nodes(n_nodes: int, overshoot: float, n: int = 400) -> np.ndarray:
    """A trunk angle that meets the upper bound at every node (on it at the middle node) and,
    sampled at 1 kHz, crosses it between nodes by ``overshoot``: the bound at the nodes plus
    a bump of that height between each pair of nodes around the middle one."""
    t = np.linspace(0.0, 1.0, n)
    nodes = np.linspace(0.0, 1.0, n_nodes + 1)
    phase = np.interp(t, nodes, np.arange(n_nodes + 1))  # node index, fractional
    bump = np.sin(np.pi * (phase % 1.0)) ** 2            # 0 at the nodes, 1 halfway
    near_middle = np.abs(phase - n_nodes / 2) <= 1.0
    return TRUNK[1] - 0.05 * (1 - near_middle) + overshoot * bump * near_middle


def test_the_excess_of_each_bound_and_the_first_one_crossed() -> None:
    """e = (lo - min Q3, max Q3 - hi, h_min - min CoM_y); a step falls by the first bound of
    FALL_BOUNDS with e > its tolerance, named, with the sample beyond it."""
    step = plan(q3_peak=0.5, com_low=0.25)
    e = excesses(step, TRUNK, H_MIN)
    assert e == pytest.approx((TRUNK[0] + 0.1, 0.5 - TRUNK[1], H_MIN - 0.25), abs=1e-4)
    assert visible_fall(step, RULE) is None and first_fall(step, RULE) is None
    cases = [("Q3", lambda x: np.minimum(x, TRUNK[0] - 0.0081), 0),
             ("Q3", lambda x: np.maximum(x, TRUNK[1] + 0.0081), 1),
             ("CoM_y", lambda x: np.minimum(x, H_MIN - 0.0021), 2)]
    for series, edit, k in cases:
        falling = {**step, series: edit(step[series])}
        assert visible_fall(falling, RULE) == FALL_BOUNDS[k]
        fall = first_fall(falling, RULE)
        assert fall == Fall(k, float(falling[series].max() if k == 1 else falling[series].min()))
    assert FALL_BOUNDS == ("Q3 below psv.trunk_range", "Q3 above psv.trunk_range",
                           "CoM_y below psv.min_com_height")
    # several bounds crossed: the first in that order is named
    both = {**step, "Q3": np.full(300, 2.0), "CoM_y": np.full(300, 0.1)}
    assert visible_fall(both, RULE) == "Q3 above psv.trunk_range"
    both["Q3"][7] = -2.0
    assert visible_fall(both, RULE) == "Q3 below psv.trunk_range"


@pytest.mark.parametrize(("series", "k", "limit", "sign"), [
    ("Q3", 0, TRUNK[0], -1.0), ("Q3", 1, TRUNK[1], 1.0), ("CoM_y", 2, H_MIN, -1.0)])
def test_a_crossing_by_more_than_the_tolerance_is_caught_by_less_it_is_not(
        series: str, k: int, limit: float, sign: float) -> None:
    rule = FallRule(TRUNK, H_MIN, 0.008, 0.002)
    tolerance = rule.tolerances[k]
    for by, caught in ((tolerance * 1.01, True), (tolerance * 0.99, False), (0.0, False),
                       (-0.01, False), (tolerance + 1e-9, True), (tolerance - 1e-9, False)):
        step = plan()
        step[series][150] = limit + sign * by
        assert (visible_fall(step, rule) == FALL_BOUNDS[k]) is caught, (by, caught)
    # a zero tolerance catches any crossing, and a sample on the bound is no crossing
    strict = FallRule(TRUNK, H_MIN, 0.0, 0.0)
    step = plan()
    step[series][150] = limit
    assert visible_fall(step, strict) is None
    step[series][150] = float(np.nextafter(limit, sign * np.inf))
    assert visible_fall(step, strict) == FALL_BOUNDS[k]


def test_only_the_series_given_are_checked() -> None:
    """A request without Q3 (or CoM_y) is not checked against that series' bounds."""
    falling = {**plan(), "Q3": np.full(300, 1.5), "CoM_y": np.full(300, 0.1)}
    assert visible_fall(falling, RULE) == "Q3 above psv.trunk_range"
    no_trunk = {k: v for k, v in falling.items() if k != "Q3"}
    assert visible_fall(no_trunk, RULE) == "CoM_y below psv.min_com_height"
    assert visible_fall({k: v for k, v in no_trunk.items() if k != "CoM_y"}, RULE) is None
    assert visible_fall({}, RULE) is None
    assert excesses({}, TRUNK, H_MIN) == (-math.inf, -math.inf, -math.inf)


def test_the_rule_validates_and_round_trips() -> None:
    assert FallRule(trunk_range=TRUNK, min_com_height=H_MIN, tolerance=0.008,
                    com_height_tolerance=0.002) == RULE
    assert RULE.tolerances == (0.008, 0.008, 0.002) and RULE.limits == (*TRUNK, H_MIN)
    assert FallRule.from_json(json.loads(json.dumps(RULE.to_json()))) == RULE
    assert FallRule([-0.5, 0.5], 0.2, 0, 0).trunk_range == (-0.5, 0.5)
    for bad in ((TRUNK, H_MIN, -1e-3, 0.0), (TRUNK, H_MIN, 0.0, -1.0),
                ((0.5, -0.5), H_MIN, 0.0, 0.0), (TRUNK, math.nan, 0.0, 0.0),
                (TRUNK, H_MIN, math.inf, 0.0), (TRUNK, H_MIN, 0.0, math.nan)):
        with pytest.raises(ValueError, match="fall rule"):
            FallRule(*bad)


def test_certified_plans_crossing_between_nodes_are_not_falls() -> None:
    """Plans that meet the bounds at their nodes but cross them between nodes (up to 0.008 rad,
    as on the quick profile): the tolerance is their largest excess, none of them is caught,
    and a step crossing by a little more is."""
    overshoots = [0.0, 0.002, 0.0057, 0.008, 0.0031]
    plans = [{**plan(400), "Q3": between_nodes(12, o)} for o in overshoots]
    plans.append({**plan(400), "Q3": -between_nodes(12, 0.004)})  # the lower end
    plans.append({**plan(400, com_low=H_MIN - 3e-4)})             # the CoM floor
    trunk, com = certified_tolerances(plans, TRUNK, H_MIN)
    assert trunk == pytest.approx(0.008, abs=1e-4) and com == pytest.approx(3e-4, abs=1e-5)
    rule = certified_rule(plans, TRUNK, H_MIN)
    assert (rule.tolerance, rule.com_height_tolerance) == (trunk, com)
    assert [visible_fall(p, rule) for p in plans] == [None] * len(plans)
    beyond = {**plan(400), "Q3": between_nodes(12, trunk + 1e-4)}
    assert visible_fall(beyond, rule) == "Q3 above psv.trunk_range"
    assert visible_fall({**plan(400), "Q3": -between_nodes(12, trunk + 1e-4)},
                        rule) == "Q3 below psv.trunk_range"
    assert visible_fall({**plan(400), "Q3": between_nodes(12, trunk - 1e-4)}, rule) is None
    # plans that stay inside give no tolerance
    assert certified_tolerances([plan(), plan(q3_peak=0.6)], TRUNK, H_MIN) == (0.0, 0.0)
    assert certified_tolerances([], TRUNK, H_MIN) == (0.0, 0.0)


def write_steps(path: Path, steps: list[dict[str, np.ndarray]], label: list[int]) -> None:
    """A balanced-step table of ``steps`` (stable where ``label`` is 1), in row groups of two
    rows."""
    table = pa.table({"condition_id": np.arange(len(steps), dtype=np.int64),
                      "status": ["stable" if y == 1 else "unstable" for y in label],
                      "label": pa.array(label, pa.int8()),
                      **{s: pa.array([step[s] for step in steps], pa.list_(pa.float64()))
                         for s in SERIES}})
    pq.write_table(table, path, row_group_size=2)


def test_the_tolerance_comes_from_the_stable_rows_of_the_balanced_set(tmp_path: Path) -> None:
    """A tiny balanced set whose stable steps cross by known amounts (0.003 and 0.006 rad
    above, 0.001 rad below the trunk range, 1e-3 m below the CoM floor): every stable row
    counts (several row groups, lengths differ), the unstable ones do not, however far they
    fall; none of the stable steps is caught, the falling unstable one is."""
    steps = [{**plan(300), "Q3": between_nodes(12, 0.003, 300)},
             {**plan(500, q3_peak=3.0, com_low=0.0)},        # unstable: a visible fall
             {**plan(200), "Q3": between_nodes(12, 0.006, 200)},
             {**plan(350, com_low=H_MIN - 1e-3)},
             {**plan(250), "Q3": -between_nodes(12, 0.001, 250)}]
    label = [1, 0, 1, 1, 1]
    path = tmp_path / "steps.parquet"
    write_steps(path, steps, label)
    read = list(certified_plans(path))
    assert len(read) == 4
    for got, want in zip(read, [s for s, y in zip(steps, label, strict=True) if y == 1],
                         strict=True):
        assert set(got) == {"Q3", "CoM_y"}
        for s in got:
            np.testing.assert_array_equal(got[s], want[s])
    rule = fall_rule(path, TRUNK, H_MIN)
    assert rule == certified_rule([s for s, y in zip(steps, label, strict=True) if y == 1],
                                  TRUNK, H_MIN)
    assert rule.tolerance == pytest.approx(0.006, abs=1e-4)
    assert rule.com_height_tolerance == pytest.approx(1e-3, abs=1e-5)
    assert visible_fall(steps[1], rule) == "Q3 above psv.trunk_range"
    assert [visible_fall(s, rule) for s, y in zip(steps, label, strict=True) if y] == [None] * 4


def test_the_excesses_are_the_terms_of_the_reports_crossing_score() -> None:
    """report.leakage.plan_exceedance = max_k e_k, on steps inside, across each bound and
    across several (the two layers cannot share the code)."""
    rng = np.random.default_rng(4)
    for _ in range(50):
        step = plan(int(rng.integers(150, 400)), q3_peak=float(rng.uniform(-0.5, 1.5)),
                    com_low=float(rng.uniform(0.1, 0.32)))
        step["Q3"] = step["Q3"] - float(rng.uniform(0.0, 1.0)) * (rng.random() < 0.3)
        assert max(excesses(step, TRUNK, H_MIN)) == plan_exceedance(
            step["Q3"], step["CoM_y"], TRUNK, H_MIN)


def classifier_manifest(rule: FallRule | None, margin: float = 0.1) -> tuple[
        ChampionManifest, RandomForestClassifier]:
    rng = np.random.default_rng(1)
    forest = RandomForestClassifier(n_estimators=3, random_state=0).fit(
        rng.normal(size=(40, 2)), rng.integers(0, 2, 40))
    bounds, reaches = physical_bounds(RABBIT, SERIES)
    domain = StepDomain(SERIES, bounds, reaches,
                        Envelope(COLUMNS, (-0.5, 0.2), (0.7, 0.35), margin))
    entries = ({"name": "mean", "params": {}}, {"name": "minimum", "params": {}})
    manifest = ChampionManifest(
        candidate="statistical/top-mdi", family="statistical", method="mdi", series=SERIES,
        entries=entries, columns=COLUMNS, threshold=0.0, min_samples=150, max_samples=10_000,
        operating_point={"threshold": 0.0}, domain=domain, fall_rule=rule)
    return manifest, forest


def as_array(step: dict[str, np.ndarray]) -> np.ndarray:
    return np.stack([step[s] for s in SERIES])


def test_the_classifier_answers_a_falling_step_unstable_naming_the_bound(tmp_path: Path) -> None:
    """Through the artifact: a step whose Q3 rises past the trunk range gets stable false,
    p_stable 0, in_domain true and the bound, the forest not asked; its features are not
    computed (a constant trunk at 2 rad, whose features are undefined, is answered); a step
    beyond a physical bound is answered by the domain first; a falling step outside the
    training envelope is named a fall."""
    manifest, forest = classifier_manifest(RULE)
    save_champion(manifest, forest, tmp_path)
    assert json.loads((tmp_path / MANIFEST_FILE).read_text())["fall_rule"] == RULE.to_json()
    classifier = load_classifier(tmp_path)
    assert classifier.falls == RULE and classifier.fall_rows == (("Q3", 0), ("CoM_y", 1))
    genuine = plan()
    over = {**genuine, "Q3": genuine["Q3"] + (TRUNK[1] + 0.01 - genuine["Q3"].max())}
    under = {**genuine, "CoM_y": genuine["CoM_y"] - (genuine["CoM_y"].min() - H_MIN + 0.005)}
    constant = {**genuine, "Q3": np.full(300, 2.0)}
    underground = {**genuine, "CoM_y": genuine["CoM_y"] - 0.35}   # below 0 and below h_min
    steps = [genuine, over, under, constant, underground]
    answers = classifier.answer([as_array(s) for s in steps])
    ok, q3, com, flat, ground = answers
    assert ok.in_domain and ok.fall is None and ok.visible_fall == ""
    assert ok.p_stable == classifier.predict_proba([as_array(genuine)])[0]
    for answer, name in ((q3, "Q3 above psv.trunk_range"), (com, "CoM_y below psv.min_com_height"),
                         (flat, "Q3 above psv.trunk_range")):
        assert (answer.stable, answer.p_stable, answer.in_domain, answer.domain) == (
            False, 0.0, True, "")
        assert answer.visible_fall == name and answer.fall_bound == FALL_BOUNDS.index(name)
    assert q3.fall.value == over["Q3"].max() and com.fall.value == under["CoM_y"].min()
    # the hook other code scores answers with: the bound, "" for none
    assert [answered_fall(a) for a in answers] == [a.visible_fall for a in answers] == [
        "", "Q3 above psv.trunk_range", "CoM_y below psv.min_com_height",
        "Q3 above psv.trunk_range", ""]
    # the physical bound first: no fall is named for a step no robot plans
    assert not ground.in_domain and ground.fall is None and ground.visible_fall == ""
    assert ground.domain.startswith("CoM_y min") and not ground.stable
    # the flat trunk's mean (2 rad) is far outside the envelope: the fall is what is named
    assert classifier.answer_step(constant).visible_fall == "Q3 above psv.trunk_range"
    assert classifier.predict_step(over) == 0.0

    # the rule off: the forest answers the same steps (the domain still refuses the underground
    # one; the flat trunk's features leave the envelope)
    off_manifest, _ = classifier_manifest(None)
    off = off_manifest.classifier(forest)
    answers_off = off.answer([as_array(s) for s in steps])
    assert [a.fall for a in answers_off] == [None] * len(steps)
    assert [answered_fall(a) for a in answers_off] == [""] * len(steps)
    assert [a.in_domain for a in answers_off] == [True, True, True, False, False]
    np.testing.assert_array_equal([a.p_stable for a in answers_off[:3]], off.predict_proba(
        [as_array(s) for s in steps[:3]]))
    assert "Q3__mean" in answers_off[3].domain


def test_a_classifier_without_the_trunk_series_checks_only_the_com_height() -> None:
    """The request holds only the classifier's series: without Q3 its bounds are not checked."""
    manifest, forest = classifier_manifest(RULE)
    classifier = manifest.classifier(forest)
    series = ("CoM_y", "PSW_x", "PSW_y")
    bounds, reaches = physical_bounds(RABBIT, series)
    entries = ({"name": "minimum", "params": {}},)
    columns = ("CoM_y__minimum",)
    partial = ChampionManifest(
        candidate="statistical/top-mdi", family="statistical", method="mdi", series=series,
        entries=entries, columns=columns, threshold=0.0, min_samples=150, max_samples=10_000,
        operating_point={"threshold": 0.0}, fall_rule=RULE,
        domain=StepDomain(series, bounds, reaches, Envelope(columns, (0.0,), (0.4,), 0.0)))
    rng = np.random.default_rng(2)
    small = RandomForestClassifier(n_estimators=2, random_state=0).fit(
        rng.uniform(0.2, 0.4, (30, 1)), rng.integers(0, 2, 30))
    classifier = partial.classifier(small)
    assert classifier.fall_rows == (("CoM_y", 0),)
    step = plan()
    trunk_only = {s: step[s] for s in series}  # its Q3 would fall; it is not in the request
    assert classifier.answer_step(trunk_only).fall is None
    low = {**trunk_only, "CoM_y": np.full(300, 0.2)}
    assert classifier.answer_step(low).visible_fall == "CoM_y below psv.min_com_height"


def test_an_artifact_without_the_fall_rule_is_refused(tmp_path: Path) -> None:
    manifest, forest = classifier_manifest(None)
    save_champion(manifest, forest, tmp_path)
    assert load_champion(tmp_path)[0].fall_rule is None  # off: null, and loads
    old = json.loads((tmp_path / MANIFEST_FILE).read_text())
    del old["fall_rule"]
    (tmp_path / MANIFEST_FILE).write_text(json.dumps(old))
    with pytest.raises(ValueError, match=r"has no 'fall_rule'.*rerun the register stage"):
        load_classifier(tmp_path)
