"""The embedded C export (serving/c_export/), compiled with the real gcc: every feature of the
registry (defaults, non-default parameters, every family of params.yaml) against the Python
implementation, and a whole classifier's answers (labels, probabilities, the domain decision:
the first bound broken and its value, and the visible fall) on held-out, out-of-domain and
visibly falling steps."""

from __future__ import annotations

import dataclasses
import shutil
import subprocess
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pytest
import yaml
from sklearn.ensemble import RandomForestClassifier

from step_viability.features.extract import (
    ExtractionPlan,
    FeatureTask,
    RaggedSeries,
    extract,
    extract_ragged,
    plan_family,
)
from step_viability.features.params import FeaturesParams
from step_viability.features.registry import FEATURES, BoundFeature, bind_feature
from step_viability.features.synthetic import SERIES, synthetic_steps
from step_viability.robot.parameters import RABBIT
from step_viability.serving.c_export import harness as c_harness
from step_viability.serving.c_export.helpers import HELPERS, INCLUDES, helpers_with_dependencies
from step_viability.serving.c_export.sources import c_sources, write_c_sources
from step_viability.serving.classifier import StepClassifier, StepInputError
from step_viability.serving.domain import (
    Envelope,
    StepDomain,
    leg_reach,
    max_com_height,
    physical_bounds,
)
from step_viability.serving.falls import FALL_BOUNDS, FallRule
from step_viability.serving.forest import FlatForest, flatten_forest

REPO_ROOT = Path(__file__).resolve().parents[1]
STRICT = (*c_harness.DEFAULT_CFLAGS, "-pedantic", "-Werror")
SLOPES = ("corr_dim", "hurst_rs", "dfa")  # least-squares slopes: 0 ± rounding when degenerate

# Non-default parameters, on top of every feature's defaults and the families of params.yaml.
VARIANTS: list[dict[str, Any]] = [
    {"name": "skewness", "params": {"bias_corrected": True}},
    {"name": "kurtosis", "params": {"excess": False}},
    {"name": "kurtosis", "params": {"bias_corrected": True}},
    {"name": "kurtosis", "params": {"excess": False, "bias_corrected": True}},
    {"name": "quantile", "params": {"q": 0.1, "method": "linear"}},
    {"name": "quantile", "params": {"q": 0.5, "method": "linear"}},
    {"name": "quantile", "params": {"q": 1 / 3, "method": "linear"}},  # 10^16: exact rounding
    {"name": "quantile", "params": {"q": 0.9}},
    {"name": "quantile", "params": {"q": 0.0}},
    {"name": "quantile", "params": {"q": 1.0, "method": "linear"}},
    {"name": "quantile", "params": {"q": 0.123456789, "method": "linear"}},
    {"name": "peaks", "params": {"support": 1}},
    {"name": "peaks", "params": {"support": 5}},
    {"name": "mean_crossings", "params": {"ties": "below"}},
    {"name": "autocorr_mean", "params": {"max_lag": 0}},
    {"name": "autocorr_mean", "params": {"max_lag": 1000}},
    {"name": "tra", "params": {"lag": 100}},
    {"name": "c3", "params": {"lag": 100}},
    {"name": "corr_dim", "params": {"emb_dim": 1}},
    {"name": "corr_dim",
     "params": {"emb_dim": 3, "lag": 2, "radii": {"min": 0.05, "max": 1.0, "factor": 1.1}}},
    {"name": "hurst_rs", "params": {"corrected": True, "unbiased": True}},
    {"name": "hurst_rs", "params": {"windows": {"min": 4, "max_fraction": 0.5, "factor": 1.1},
                                    "corrected": True}},
    {"name": "dfa", "params": {"order": 0}},
    {"name": "dfa", "params": {"order": 2, "overlap": True}},
    {"name": "dfa", "params": {"order": 3,
                               "windows": {"min": 10, "max_fraction": 0.3, "factor": 1.5}}},
    {"name": "dfa", "params": {"order": 5, "overlap": True,
                               "windows": {"min": 8, "max_fraction": 0.5, "factor": 1.3}}},
    # parameters beyond a C int, which the export clamps where that changes nothing
    {"name": "peaks", "params": {"support": 10**12}},
    {"name": "autocorr_mean", "params": {"max_lag": 10**12}},
    {"name": "tra", "params": {"lag": 10**12}},
    {"name": "corr_dim", "params": {"emb_dim": 10**10}},
]


@pytest.fixture(scope="module")
def gcc() -> str:
    if shutil.which("gcc") is None:
        pytest.skip("gcc is not on the PATH: the C export is tested by compiling it")
    return "gcc"


def _distinct(entries: list[dict[str, Any]]) -> list[dict[str, Any]]:
    seen, kept = set(), []
    for entry in entries:
        bound = bind_feature(entry["name"], entry.get("params"))
        key = (bound.name, repr(sorted(bound.params.items())))
        if key not in seen:
            seen.add(key)
            kept.append(entry)
    return kept


def _all_entries() -> list[dict[str, Any]]:
    families = yaml.safe_load((REPO_ROOT / "params.yaml").read_text())["features"]["families"]
    entries = [entry for family in families.values() for entry in family]
    return _distinct(entries + [{"name": name} for name in FEATURES] + VARIANTS)


def _one_leaf_forest(n_features: int) -> FlatForest:
    """A forest of one leaf: a classifier whose columns are only there to be computed."""
    one = np.array([-1], dtype=np.int32)
    return FlatForest(one, np.zeros(1), one.copy(), one.copy(), np.array([0.5]),
                      np.zeros(1, dtype=np.int32), n_features)


def _open_domain(plan: ExtractionPlan) -> StepDomain:
    """No physical bound and an envelope no feature leaves: for classifiers whose features are
    tested, not their domain."""
    k = len(plan.columns)
    return StepDomain(plan.series, (), (), Envelope(plan.columns, (-1e300,) * k, (1e300,) * k,
                                                    0.0))


def _classifier(entries: list[dict[str, Any]], columns: list[str] | None = None,
                forest: FlatForest | None = None, threshold: float = 0.5,
                domain: StepDomain | None = None) -> StepClassifier:
    config = FeaturesParams.model_validate({"series": list(SERIES), "families": {"f": entries}})
    plan = plan_family(config, "f")
    if columns is not None:
        plan = plan.select(columns)
    return StepClassifier(plan, forest or _one_leaf_forest(len(plan.columns)), threshold,
                          150, 10_000, domain or _open_domain(plan))


def _build(classifier: StepClassifier, directory: Path, gcc: str, **options: Any) -> Path:
    write_c_sources(classifier, directory, **options)
    return c_harness.compile_harness(directory, cc=gcc, flags=STRICT)


def _steps(lengths: list[int], seed: int) -> list[npt.NDArray[np.float64]]:
    series = synthetic_steps(lengths, seed)
    return [np.stack([series[s][i] for s in SERIES]) for i in range(len(lengths))]


@pytest.fixture(scope="module")
def feature_steps() -> list[npt.NDArray[np.float64]]:
    """Varied lengths (150-450, one of 2000), short and empty steps where features are NaN, a step
    with constant series, one of small integers (samples equal to the mean: ties), one with an
    offset, one piecewise constant at levels that are not binary fractions (windows of equal
    samples whose float mean misses their value: Hurst and DFA leave them out), and one with an
    infinite sample in CoM_y."""
    rng = np.random.default_rng(5)
    steps = _steps([*rng.integers(150, 451, 15).tolist(), 1, 2, 3, 4, 5, 8, 12, 20, 40, 2000], 3)
    constant = steps[0].copy()
    constant[0], constant[3] = 0.25, 0.0
    integers = rng.integers(-2, 3, size=(len(SERIES), 300)).astype(np.float64)
    piecewise = np.stack([0.53 + 0.001 * (np.arange(180) // run) for run in (4, 6, 15, 18)])
    infinite = steps[3].copy()
    infinite[1, 7] = np.inf
    return [*steps, np.empty((len(SERIES), 0)), constant, integers, steps[2] + 100.0, piecewise,
            infinite]


def _assert_features_match(classifier: StepClassifier, c_values: npt.NDArray[np.float64],
                           steps: list[npt.NDArray[np.float64]]) -> None:
    python = np.array([extract(classifier.plan, step)[0] for step in steps])
    assert c_values.shape == python.shape
    mismatched = np.isnan(c_values) != np.isnan(python)
    assert not mismatched.any(), [
        (classifier.columns[j], int(i)) for i, j in zip(*np.nonzero(mismatched), strict=True)]
    for j, column in enumerate(classifier.column_features()):
        atol = 1e-12 if column.feature.name in SLOPES else 0.0
        np.testing.assert_allclose(c_values[:, j], python[:, j], rtol=1e-9, atol=atol,
                                   equal_nan=True, err_msg=column.column)


def test_every_feature_matches_python(gcc: str, tmp_path: Path,
                                      feature_steps: list[npt.NDArray[np.float64]]) -> None:
    """Every registry feature, with its defaults, the params.yaml families' parameters and
    the VARIANTS, on every series: the C value is Python's to 1e-9 (NaN where Python's is)."""
    classifier = _classifier(_all_entries())
    assert {c.feature.name for c in classifier.column_features()} == set(FEATURES)
    harness = _build(classifier, tmp_path, gcc)
    assert c_harness.harness_columns(harness) == list(classifier.columns)
    values = c_harness.harness_features(harness, feature_steps)
    _assert_features_match(classifier, values, feature_steps)
    # most features follow Python operation by operation: the bulk agrees bit for bit
    python = np.array([extract(classifier.plan, step)[0] for step in feature_steps])
    assert np.mean((values == python) | np.isnan(python)) > 0.75
    # an infinite sample only spoils the features of its series (CoM_y)
    on_com = np.array([c.series_index == 1 for c in classifier.column_features()])
    assert np.isnan(values[-1, on_com]).all() and not np.isnan(values[3, on_com]).all()
    np.testing.assert_array_equal(values[-1, ~on_com], values[3, ~on_com])


def test_runtime_tables_match_python(gcc: str, tmp_path: Path,
                                     feature_steps: list[npt.NDArray[np.float64]]) -> None:
    """With tables only for series of up to 16 samples, DFA's detrending bases and Hurst's
    log E[R/S]_n are computed at run time: still Python's values to 1e-9."""
    entries = [e for e in _all_entries() if e["name"] in ("hurst_rs", "dfa")]
    classifier = _classifier(entries)
    source = c_sources(classifier, table_samples=16)["step_viability.c"]
    assert "sv_polynomial_basis(size" in source and "sv_log_expected_rs(size" in source
    harness = _build(classifier, tmp_path, gcc, table_samples=16)
    _assert_features_match(classifier, c_harness.harness_features(harness, feature_steps),
                           feature_steps)


def _features_of(plan: ExtractionPlan, steps: list[npt.NDArray[np.float64]]
                 ) -> npt.NDArray[np.float64]:
    ragged = {name: RaggedSeries.from_arrays([step[s] for step in steps])
              for s, name in enumerate(SERIES)}
    return extract_ragged(plan, ragged)


MIXED = [  # one feature of each family of params.yaml, and three advanced ones
    {"name": "quantile", "params": {"q": 0.1, "method": "higher"}},
    {"name": "autocorr_mean", "params": {"max_lag": 40}},
    {"name": "corr_dim",
     "params": {"emb_dim": 2, "lag": 1, "radii": {"min": 0.1, "max": 0.5, "factor": 1.03}}},
    {"name": "hurst_rs", "params": {"windows": {"min": 8, "max_fraction": 0.25, "factor": 1.2}}},
    {"name": "dfa", "params": {"windows": {"min": 4, "max_fraction": 0.1, "factor": 1.2}}},
]
MIXED_COLUMNS = ["Q3__quantile", "CoM_y__autocorr_mean", "PSW_x__corr_dim", "PSW_y__dfa",
                 "Q3__hurst_rs"]


@pytest.fixture(scope="module")
def trained(gcc: str, tmp_path_factory: pytest.TempPathFactory
            ) -> tuple[StepClassifier, Path, list[npt.NDArray[np.float64]]]:
    """A 30-tree forest on 5 columns of three families and four series, fitted on 300
    synthetic steps (their CoM lowered by 0.2 m to this robot's heights), its domain (RABBIT's
    physical bounds, the training envelope with a 5% margin), its harness, and 120 held-out
    steps."""
    rng = np.random.default_rng(0)
    steps = _steps(rng.integers(150, 451, 420).tolist(), 7)
    for step in steps:
        step[1] -= 0.2  # the synthetic CoM is at 0.5 m, above the robot's reach
    plan = _classifier(MIXED, MIXED_COLUMNS).plan
    X = _features_of(plan, steps[:300])
    z = (X - X.mean(axis=0)) / X.std(axis=0)
    y = (z @ np.array([1.0, -0.7, 0.5, 0.8, -0.6]) + rng.normal(0.0, 0.5, len(z)) > 0)
    forest = RandomForestClassifier(n_estimators=30, random_state=0).fit(X, y.astype(int))
    domain = StepDomain(plan.series, *physical_bounds(RABBIT, plan.series),
                        Envelope.of(plan.columns, X, 0.05))
    classifier = _classifier(MIXED, MIXED_COLUMNS, flatten_forest(forest), threshold=0.4,
                             domain=domain)
    harness = _build(classifier, tmp_path_factory.mktemp("trained"), gcc)
    return classifier, harness, steps[300:]


def _assert_answers_match(classifier: StepClassifier, harness: Path,
                          steps: list[npt.NDArray[np.float64]]) -> c_harness.HarnessAnswers:
    """The C answers are Python's: probabilities to 1e-12, the labels, the domain decision:
    in the domain or not, the first bound broken and the value that broke it (to 1e-9), and the
    visible fall with its sample."""
    python = classifier.answer(steps)
    c = c_harness.harness_answers(harness, steps)
    np.testing.assert_allclose(c.p_stable, [a.p_stable for a in python], rtol=0.0, atol=1e-12)
    np.testing.assert_array_equal(c.label, [int(a.stable) for a in python])
    np.testing.assert_array_equal(c.in_domain, [int(a.in_domain) for a in python])
    np.testing.assert_array_equal(c.bound, [a.first_bound for a in python])
    np.testing.assert_array_equal(c.fall, [a.fall_bound for a in python])
    # the value: bit for bit for a sample, to rounding for some features (see the features)
    np.testing.assert_allclose(c.value, [a.violations[0].value if a.violations else
                                         a.fall.value if a.fall else np.nan
                                         for a in python], rtol=1e-9, atol=0.0)
    return c


def test_classifier_labels_and_probabilities(
        trained: tuple[StepClassifier, Path, list[npt.NDArray[np.float64]]]) -> None:
    """On 120 held-out steps the C classifier gives Python's answers: labels, domain decisions
    and probabilities (to 1e-12; in practice bit for bit)."""
    classifier, harness, held_out = trained
    c = _assert_answers_match(classifier, harness, held_out)
    assert 0 < c.label.sum() < len(c.label)  # both classes: the threshold is exercised
    inside = c.in_domain == 1
    assert inside.mean() > 0.9
    np.testing.assert_allclose(c.p_stable[inside],
                               classifier.predict_proba([s for s, i in zip(held_out, inside,
                                                                           strict=True) if i]),
                               rtol=0.0, atol=1e-12)
    _assert_features_match(classifier, c_harness.harness_features(harness, held_out), held_out)


def _beyond(value: float) -> float:
    """The next double beyond ``value``, away from zero (just outside a bound at ``value``)."""
    return float(np.nextafter(value, np.copysign(np.inf, value)))


def test_out_of_domain_steps_are_answered_alike_in_c(
        trained: tuple[StepClassifier, Path, list[npt.NDArray[np.float64]]], gcc: str,
        tmp_path: Path) -> None:
    """Steps no robot plans (every series constant at 1.0, a CoM 5 m high) and steps one double
    beyond each physical bound get in_domain 0, label 0, p_stable 0 and the bound Python names,
    with the same value; a step exactly on every physical bound breaks none. A feature outside the
    training envelope names its column, in C as in Python."""
    classifier, harness, held_out = trained
    base = held_out[0]
    n = base.shape[1]

    def edited(row: int, values: Any) -> npt.NDArray[np.float64]:
        step = base.copy()
        step[row] = values
        return step

    h_max, reach = max_com_height(RABBIT), leg_reach(RABBIT)
    names = classifier.domain.bound_names()
    cases = {
        "constant 1.0": (np.ones_like(base), "CoM_y <= "),
        "CoM 5 m high": (edited(1, np.full(n, 5.0)), "CoM_y <= "),
        "CoM just above its reach": (edited(1, np.r_[base[1, :-1], _beyond(h_max)]), "CoM_y <= "),
        "CoM just below the ground": (edited(1, np.r_[base[1, :-1], -5e-324]), "CoM_y >= "),
        "trunk past -pi": (edited(0, np.r_[_beyond(-np.pi), base[0, 1:]]), "Q3 >= "),
        "swing foot beyond the legs": (edited(2, np.r_[base[2, :-1], reach * (1 + 1e-15)]),
                                       "PSW_x^2"),
    }
    cases["swing foot beyond the legs"][0][3, -1] = 0.0
    steps = [step for step, _ in cases.values()]
    c = _assert_answers_match(classifier, harness, steps)
    for (name, (_, bound)), k in zip(cases.items(), c.bound, strict=True):
        assert names[k].startswith(bound), (name, names[k])
    assert (c.in_domain == 0).all() and (c.label == 0).all() and (c.p_stable == 0).all()
    answers = classifier.answer(steps)
    assert answers[1].domain == "CoM_y max 5 m above the robot's reach (0.3899 m)"
    assert "CoM_y max 1 m above the robot's reach" in answers[0].domain
    assert "(PSW_x, PSW_y) 1.414 m from the stance foot, beyond the legs' reach" in \
        answers[0].domain

    on_bounds = base.copy()
    on_bounds[1, :2] = (0.0, h_max)
    on_bounds[0, 0] = -np.pi
    on_bounds[2:, -1] = (reach, 0.0)
    assert classifier.domain.series_violations(on_bounds) == []
    on = _assert_answers_match(classifier, harness, [on_bounds])  # its features may not be
    assert on.bound[0] == -1 or on.bound[0] >= classifier.domain.first_envelope_bound

    # the envelope: column 2 (PSW_x__corr_dim) of a held-out step above a narrowed maximum
    features = classifier.features(base)
    envelope = classifier.domain.envelope
    minimum = [min(lo, float(f)) for lo, f in zip(envelope.minimum, features, strict=True)]
    maximum = [max(hi, float(f)) for hi, f in zip(envelope.maximum, features, strict=True)]
    maximum[2] = float(features[2]) - 1e-9
    minimum[2] = min(minimum[2], maximum[2])
    narrow = dataclasses.replace(classifier, domain=dataclasses.replace(
        classifier.domain, envelope=Envelope(envelope.columns, tuple(minimum), tuple(maximum),
                                             0.0)))
    narrow_harness = _build(narrow, tmp_path, gcc)
    c = _assert_answers_match(narrow, narrow_harness, [base])
    assert narrow.domain.bound_names()[c.bound[0]].startswith("PSW_x__corr_dim <= ")
    assert narrow.answer([base])[0].domain.startswith("PSW_x__corr_dim ")
    assert "above the training envelope" in narrow.answer([base])[0].domain


def test_the_domain_constants_are_in_the_source(
        trained: tuple[StepClassifier, Path, list[npt.NDArray[np.float64]]]) -> None:
    """The bounds are emitted as constants computed from the robot's parameters and the
    training envelope, named as Python names them; a NaN in a series only the domain reads
    (PSW_x is no column's) makes the step undefined, as Python refuses it."""
    classifier, harness, held_out = trained
    sources = c_sources(classifier)
    source, header = sources["step_viability.c"], sources["step_viability.h"]
    names = classifier.domain.bound_names()
    assert f"#define SV_N_BOUNDS {len(names)}" in header and "sv_answer_work" in header
    assert all(f'"{name}"' in source for name in names)
    for constant in (max_com_height(RABBIT), leg_reach(RABBIT) ** 2, np.pi,
                     *classifier.domain.envelope.low, *classifier.domain.envelope.high):
        assert repr(float(constant)) in source, constant
    lost = held_out[0].copy()
    lost[2, 5] = np.nan
    with pytest.raises(StepInputError, match="sample 5 is nan"):
        classifier.validated([dict(zip(SERIES, lost, strict=True))])
    c = c_harness.harness_answers(harness, [lost])
    assert (c.in_domain[0], c.label[0], np.isnan(c.p_stable[0])) == (-1, -1, True)


TRUNK = (-0.7853982, 0.7853982)
H_MIN = 0.231


def test_visible_falls_are_answered_alike_in_c(
        trained: tuple[StepClassifier, Path, list[npt.NDArray[np.float64]]], gcc: str,
        tmp_path: Path) -> None:
    """With the fall rule: a held-out step whose Q3 crosses an end of the trunk range, or whose
    CoM_y crosses the floor, by more than the tolerance gets label 0, p_stable 0, in_domain 1,
    no domain bound and the fall Python names, with its sample; by less, the forest answers, as
    in Python; a step beyond a physical bound is answered by the domain first. The same steps
    without the rule: no fall. A classifier without Q3 checks only CoM_y."""
    classifier, plain_harness, held_out = trained
    rule = FallRule(TRUNK, H_MIN, 0.008, 0.001)
    falling = dataclasses.replace(classifier, falls=rule)
    harness = _build(falling, tmp_path / "rule", gcc)
    base = held_out[0]

    def edited(row: int, value: float) -> npt.NDArray[np.float64]:
        step = base.copy()
        step[row, 100] = value
        return step

    cases = {  # name: (step, the fall's index or -1)
        "Q3 above by more": (edited(0, TRUNK[1] + 0.008 + 1e-6), 1),
        "Q3 above by less": (edited(0, TRUNK[1] + 0.008 - 1e-6), -1),
        "Q3 below by more": (edited(0, TRUNK[0] - 0.008 - 1e-6), 0),
        "CoM_y below by more": (edited(1, H_MIN - 0.001 - 1e-6), 2),
        "CoM_y below by less": (edited(1, H_MIN - 0.001 + 1e-6), -1),
        "CoM_y below the ground": (edited(1, -0.01), -1),
        "Q3 past pi": (edited(0, 4.0), -1),
        "genuine": (base, -1),
    }
    steps = [step for step, _ in cases.values()]
    c = _assert_answers_match(falling, harness, steps)
    assert c.fall.tolist() == [k for _, k in cases.values()]
    fell = c.fall >= 0
    assert (c.label[fell] == 0).all() and (c.p_stable[fell] == 0).all()
    assert (c.in_domain[fell] == 1).all() and (c.bound[fell] == -1).all()
    assert c.value[fell].tolist() == [TRUNK[1] + 0.008 + 1e-6, TRUNK[0] - 0.008 - 1e-6,
                                      H_MIN - 0.001 - 1e-6]
    assert [FALL_BOUNDS[k] for k in c.fall[fell]] == [
        a.visible_fall for a in falling.answer(steps) if a.fall is not None]
    assert c.in_domain[5:7].tolist() == [0, 0]  # the physical bounds first
    compared = c_harness.agreement(c, falling.answer(steps))
    assert compared["falls_equal"] and compared["n_visible_falls"] == 3
    source = c_sources(falling)["step_viability.c"]
    assert all(f'"{name}"' in source for name in FALL_BOUNDS)
    assert all(repr(v) in source for v in (*TRUNK, H_MIN, 0.008, 0.001))

    plain = _assert_answers_match(classifier, plain_harness, steps)
    assert (plain.fall == -1).all()

    config = FeaturesParams.model_validate({"series": ["CoM_y", "PSW_x"],
                                            "families": {"f": [{"name": "mean"}]}})
    plan = plan_family(config, "f")
    no_trunk = StepClassifier(plan, _one_leaf_forest(len(plan.columns)), 0.4, 150, 10_000,
                              _open_domain(plan), rule)
    assert "static const int sv_fall_series[3] = {\n    -1, -1, 0,\n};" in c_sources(
        no_trunk)["step_viability.c"]
    partial = _build(no_trunk, tmp_path / "no_trunk", gcc)
    low = np.stack([base[1], base[2]])
    low[0, 3] = H_MIN - 0.01
    c = _assert_answers_match(no_trunk, partial, [np.stack([base[1], base[2]]), low])
    assert c.fall.tolist() == [-1, 2]


def test_undefined_steps_and_timing(
        trained: tuple[StepClassifier, Path, list[npt.NDArray[np.float64]]]) -> None:
    """p_stable is NaN and the label -1 where Python refuses the step (a constant series, fewer
    than min_samples samples); --time reports microseconds per step."""
    classifier, harness, held_out = trained
    constant = held_out[0].copy()
    constant[3] = 0.02
    short = held_out[1][:, :100]
    with pytest.raises(StepInputError):
        classifier.answer([constant])
    p, labels = c_harness.run_harness(harness, [constant, short, held_out[2]])
    assert np.isnan(p[:2]).all() and labels[:2].tolist() == [-1, -1]
    assert p[2] == classifier.answer([held_out[2]])[0].p_stable
    assert c_harness.time_harness(harness, held_out[:5], repeats=3) > 0.0


def test_generated_files(gcc: str, tmp_path: Path,
                         trained: tuple[StepClassifier, Path, list[npt.NDArray[np.float64]]]
                         ) -> None:
    """Every file says it is generated, from which columns and the threshold; the Makefile
    builds the harness; only the features the classifier uses are emitted."""
    classifier = trained[0]
    paths = write_c_sources(classifier, tmp_path)
    assert sorted(p.name for p in paths) == ["Makefile", "harness.c", "step_viability.c",
                                             "step_viability.h"]
    for path in paths:
        head = path.read_text()[:4000]
        assert head.startswith(("/*", "#")) and "Generated by" in head
        assert all(column in head for column in classifier.columns)
        assert "threshold = 0.4" in head
    source = (tmp_path / "step_viability.c").read_text()
    assert source.count("static double sv_feature_") == 5
    assert "sv_select" in source and "sv_peaks" not in source and "kurtosis" not in source
    if shutil.which("make") is None:
        pytest.skip("make is not on the PATH")
    subprocess.run(["make", "-s", "CC=" + gcc], cwd=tmp_path, check=True, capture_output=True)
    assert c_harness.run_harness(tmp_path / "harness", trained[2][:3])[0].tolist() == \
        c_harness.run_harness(trained[1], trained[2][:3])[0].tolist()


def _with_feature(feature: BoundFeature) -> StepClassifier:
    plan = ExtractionPlan(tuple(SERIES), (FeatureTask("f", feature),),
                          tuple(f"{s}__f" for s in SERIES))
    return StepClassifier(plan, _one_leaf_forest(len(SERIES)), 0.5, 150, 10_000,
                          _open_domain(plan))


def test_rejects_bad_input(tmp_path: Path) -> None:
    classifier = _classifier([{"name": "mean"}])
    for name in ("step-viability", "1st", "harness", ""):
        with pytest.raises(ValueError, match="C identifier"):
            c_sources(classifier, name)
    with pytest.raises(ValueError, match="table_samples"):
        c_sources(classifier, table_samples=0)
    with pytest.raises(ValueError, match=r"quantile q=1e-20"):
        c_sources(_classifier([{"name": "quantile", "params": {"q": 1e-20}}]))
    mean = FEATURES["mean"].function
    with pytest.raises(ValueError, match="'median' has no C export"):
        c_sources(_with_feature(BoundFeature("median", {}, mean)))
    with pytest.raises(ValueError, match="not the registry's function"):
        c_sources(_with_feature(BoundFeature("variance", {}, mean)))
    with pytest.raises(ValueError, match="method"):
        c_sources(_with_feature(
            BoundFeature("quantile", {"q": 0.1, "method": "cubic"}, FEATURES["quantile"].function)))
    with pytest.raises(FileNotFoundError, match="not found"):
        c_harness.compile_harness(tmp_path, cc="no-such-compiler-here")


def test_harness_rejects_bad_steps(
        trained: tuple[StepClassifier, Path, list[npt.NDArray[np.float64]]]) -> None:
    harness, held_out = trained[1], trained[2]
    with pytest.raises(ValueError, match="expected 4 series"):
        c_harness.run_harness(harness, [held_out[0][:3]])
    with pytest.raises(ValueError, match=r"\(n_series, N\)"):
        c_harness.run_harness(harness, [held_out[0].ravel()])
    truncated = subprocess.run([str(harness)], input="1\n200 1 2 3\n", capture_output=True,
                               text=True)
    assert truncated.returncode == 2 and "expected a sample" in truncated.stderr


def test_float_cast_matches_numpy_beyond_float_range(gcc: str, tmp_path: Path) -> None:
    """The forest's float32 cast of the features, ``sv_to_float`` of the generated source,
    against numpy at and around FLT_MAX and its rounding boundary (plain ``(float)x`` is
    undefined behaviour in C99 there)."""
    source = c_sources(_classifier([{"name": "mean"}]))["step_viability.c"]
    start = source.index("static float sv_to_float")
    function = source[start:source.index("double sv_forest", start)]
    (tmp_path / "cast.c").write_text(
        "#include <float.h>\n#include <math.h>\n#include <stdio.h>\n" + function
        + 'int main(void) { double v; while (scanf("%lf", &v) == 1) '
          'printf("%.17g\\n", (double)sv_to_float(v)); return 0; }\n')
    subprocess.run([gcc, *c_harness.COMPILE_FLAGS, *c_harness.DEFAULT_CFLAGS, "-o",
                    str(tmp_path / "cast"),
                    str(tmp_path / "cast.c"), "-lm"], check=True, capture_output=True)
    top = float(np.finfo(np.float32).max)
    edge = top + 2.0**103  # half an ulp above FLT_MAX: ties round to even, i.e. to infinity
    values = [top, float(np.nextafter(top, np.inf)), edge, float(np.nextafter(edge, 0)),
              float(np.nextafter(edge, np.inf)), 1e39, 1.5, 1e-50, 3.4e38]
    values += [-v for v in values]
    out = subprocess.run([str(tmp_path / "cast")], input="\n".join(map(repr, values)),
                         capture_output=True, text=True, check=True).stdout.split()
    with np.errstate(over="ignore"):
        expected = [float(np.float32(v)) for v in values]
    assert [float(v) for v in out] == expected


def test_helper_dependencies_are_followed_at_any_depth() -> None:
    """A helper's dependencies' dependencies are emitted too (not only one level)."""
    table = {"a": (("b",), ""), "b": (("c",), ""), "c": ((), ""), "d": ((), "")}
    assert helpers_with_dependencies({"a"}, table) == {"a", "b", "c"}
    assert helpers_with_dependencies(set(), table) == set()
    assert helpers_with_dependencies({"np_var"}) == {"np_var", "np_sum"}



def test_every_runtime_helper_compiles_with_what_it_requires(gcc: str, tmp_path: Path) -> None:
    """Every runtime/*.c file compiles after the standard headers and only the helpers it
    declares it requires (helpers.REQUIRES): a missing requirement fails here."""
    for name in HELPERS:
        needed = helpers_with_dependencies({name})
        code = "".join(f"#include <{header}>\n" for header in INCLUDES) + "".join(
            helper.code for other, helper in HELPERS.items() if other in needed)
        path = tmp_path / f"{name}.c"
        path.write_text(code)
        result = subprocess.run([gcc, *c_harness.COMPILE_FLAGS, *STRICT, "-fsyntax-only",
                                 "-Wno-unused-function", str(path)], capture_output=True,
                                text=True)
        assert result.returncode == 0, (name, result.stderr)
