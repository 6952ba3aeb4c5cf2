"""The embedded C export (serving/embedded.py), compiled with the real gcc: every feature of the
registry (defaults, non-default parameters, every family of params.yaml) against the Python
implementation, and a whole classifier's labels and probabilities on held-out steps."""

from __future__ import annotations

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
from step_viability.features.registry import FEATURES, BoundFeature, bind_feature
from step_viability.features.spec import FeaturesConfig
from step_viability.features.synthetic import SERIES, synthetic_steps
from step_viability.serving import embedded
from step_viability.serving import harness as c_harness
from step_viability.serving.classifier import StepClassifier, StepInputError
from step_viability.serving.forest import FlatForest, flatten_forest

REPO_ROOT = Path(__file__).resolve().parents[1]
STRICT = ("-O2", "-Wall", "-Wextra", "-pedantic", "-Werror")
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


def _classifier(entries: list[dict[str, Any]], columns: list[str] | None = None,
                forest: FlatForest | None = None, threshold: float = 0.5) -> StepClassifier:
    config = FeaturesConfig.model_validate({"series": list(SERIES), "families": {"f": entries}})
    plan = plan_family(config, "f")
    if columns is not None:
        plan = plan.select(columns)
    return StepClassifier(plan, forest or _one_leaf_forest(len(plan.columns)), threshold,
                          150, 10_000)


def _build(classifier: StepClassifier, directory: Path, gcc: str, **options: Any) -> Path:
    embedded.write_c_sources(classifier, directory, **options)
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
    source = embedded.c_sources(classifier, table_samples=16)["step_viability.c"]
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
    synthetic steps, its harness, and 120 held-out steps."""
    rng = np.random.default_rng(0)
    steps = _steps(rng.integers(150, 451, 420).tolist(), 7)
    plan = _classifier(MIXED, MIXED_COLUMNS).plan
    X = _features_of(plan, steps[:300])
    z = (X - X.mean(axis=0)) / X.std(axis=0)
    y = (z @ np.array([1.0, -0.7, 0.5, 0.8, -0.6]) + rng.normal(0.0, 0.5, len(z)) > 0)
    forest = RandomForestClassifier(n_estimators=30, random_state=0).fit(X, y.astype(int))
    classifier = _classifier(MIXED, MIXED_COLUMNS, flatten_forest(forest), threshold=0.4)
    harness = _build(classifier, tmp_path_factory.mktemp("trained"), gcc)
    return classifier, harness, steps[300:]


def test_classifier_labels_and_probabilities(
        trained: tuple[StepClassifier, Path, list[npt.NDArray[np.float64]]]) -> None:
    """On 120 held-out steps the C classifier gives Python's labels and probabilities (to
    1e-12; in practice bit for bit)."""
    classifier, harness, held_out = trained
    p_python = classifier.predict_proba(held_out)
    p_c, labels = c_harness.run_harness(harness, held_out)
    np.testing.assert_array_equal(labels, (p_python > classifier.threshold).astype(int))
    np.testing.assert_allclose(p_c, p_python, rtol=0.0, atol=1e-12)
    assert 0 < labels.sum() < len(labels)  # both classes: the threshold is exercised
    _assert_features_match(classifier, c_harness.harness_features(harness, held_out), held_out)


def test_undefined_steps_and_timing(
        trained: tuple[StepClassifier, Path, list[npt.NDArray[np.float64]]]) -> None:
    """p_stable is NaN and the label -1 where Python refuses the step (a constant series, fewer
    than min_samples samples); --time reports microseconds per step."""
    classifier, harness, held_out = trained
    constant = held_out[0].copy()
    constant[3] = 0.02
    short = held_out[1][:, :100]
    with pytest.raises(StepInputError):
        classifier.predict_proba([constant])
    p, labels = c_harness.run_harness(harness, [constant, short, held_out[2]])
    assert np.isnan(p[:2]).all() and labels[:2].tolist() == [-1, -1]
    assert p[2] == classifier.predict_proba([held_out[2]])[0]
    assert c_harness.time_harness(harness, held_out[:5], repeats=3) > 0.0


def test_generated_files(gcc: str, tmp_path: Path,
                         trained: tuple[StepClassifier, Path, list[npt.NDArray[np.float64]]]
                         ) -> None:
    """Every file says it is generated, from which columns and the threshold; the Makefile
    builds the harness; only the features the classifier uses are emitted."""
    classifier = trained[0]
    paths = embedded.write_c_sources(classifier, tmp_path)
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
    return StepClassifier(plan, _one_leaf_forest(len(SERIES)), 0.5, 150, 10_000)


def test_rejects_bad_input(tmp_path: Path) -> None:
    classifier = _classifier([{"name": "mean"}])
    for name in ("step-viability", "1st", "harness", ""):
        with pytest.raises(ValueError, match="C identifier"):
            embedded.c_sources(classifier, name)
    with pytest.raises(ValueError, match="table_samples"):
        embedded.c_sources(classifier, table_samples=0)
    with pytest.raises(ValueError, match=r"quantile q=1e-20"):
        embedded.c_sources(_classifier([{"name": "quantile", "params": {"q": 1e-20}}]))
    mean = FEATURES["mean"].function
    with pytest.raises(ValueError, match="'median' has no C export"):
        embedded.c_sources(_with_feature(BoundFeature("median", {}, mean)))
    with pytest.raises(ValueError, match="not the registry's function"):
        embedded.c_sources(_with_feature(BoundFeature("variance", {}, mean)))
    with pytest.raises(ValueError, match="method"):
        embedded.c_sources(_with_feature(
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
    source = embedded.c_sources(_classifier([{"name": "mean"}]))["step_viability.c"]
    start = source.index("static float sv_to_float")
    function = source[start:source.index("double sv_forest", start)]
    (tmp_path / "cast.c").write_text(
        "#include <float.h>\n#include <math.h>\n#include <stdio.h>\n" + function
        + 'int main(void) { double v; while (scanf("%lf", &v) == 1) '
          'printf("%.17g\\n", (double)sv_to_float(v)); return 0; }\n')
    subprocess.run([gcc, "-std=c99", "-O2", "-o", str(tmp_path / "cast"),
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
