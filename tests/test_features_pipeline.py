"""The features section of params.yaml, extraction plans, ragged steps, the NaN report and the
featurize stage."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import yaml
from mlflow import MlflowClient
from pydantic import Field, ValidationError

from step_viability.config import load_params
from step_viability.features import statistical
from step_viability.features.extract import (
    RaggedSeries,
    extract,
    extract_ragged,
    not_computed,
    plan_family,
)
from step_viability.features.params import (
    FEATURE_PARAMETERS,
    FeatureConfigError,
    FeatureEntry,
    FeaturesParams,
    available_features,
    feature_labels,
)
from step_viability.features.registry import FEATURES, feature_of
from step_viability.features.synthetic import SERIES, synthetic_steps
from step_viability.features.table import METADATA_KEY
from step_viability.tracking.runs import RunRecord
from step_viability.tracking.store import tracking_uri
from step_viability.workspace import Layout

REPO = Path(__file__).resolve().parents[1]
PAPER_FAMILIES = ("statistical", "temporal", "advanced")


def _config(families: dict, series: tuple[str, ...] = SERIES) -> FeaturesParams:
    return FeaturesParams.model_validate({"series": list(series), "families": families})


@pytest.fixture(scope="module")
def feat_paper_config() -> FeaturesParams:
    return load_params(REPO / "params.yaml").features


# --- configuration -----------------------------------------------------------------------------


def test_params_yaml_defines_the_three_paper_families_of_28_columns(feat_paper_config):
    assert tuple(feat_paper_config.series) == SERIES
    assert tuple(feat_paper_config.families) == PAPER_FAMILIES
    plans = {family: plan_family(feat_paper_config, family) for family in PAPER_FAMILIES}
    assert {family: len(plan.columns) for family, plan in plans.items()} == dict.fromkeys(
        PAPER_FAMILIES, 28
    )
    assert [task.label for task in plans["advanced"].tasks] == [
        "tra_lag1", "tra_lag5", "c3_lag1", "c3_lag5", "corr_dim", "hurst_rs", "dfa",
    ]  # fmt: skip
    assert plans["advanced"].columns[:2] == ("Q3__tra_lag1", "Q3__tra_lag5")
    assert plans["statistical"].columns[7] == "CoM_y__mean"  # series-major
    assert len({c for plan in plans.values() for c in plan.columns}) == 84


def test_every_function_declares_the_parameters_its_name_has_in_feature_parameters():
    assert sorted(FEATURES) == sorted(FEATURE_PARAMETERS)
    assert all(FEATURES[name].params_model is FEATURE_PARAMETERS[name] for name in FEATURES)
    assert feature_of(statistical.quantile).params_model is FEATURE_PARAMETERS["quantile"]


def skewness(x, bias_corrected: bool = True):  # another default than the declared one
    return x


def quantile(x, q: Annotated[float, Field(ge=0.0, le=0.5)] = 0.1,  # another constraint
             method: Literal["higher", "linear"] = "higher"):
    return x


def kurtosis(x, excess: bool = True):  # a parameter less
    return x


def median(x):  # no declared parameters at all
    return x


@pytest.mark.parametrize("function", [skewness, quantile, kurtosis, median])
def test_a_function_whose_signature_is_not_its_declared_parameters_is_refused(function):
    with pytest.raises(FeatureConfigError, match=function.__name__):
        feature_of(function)


def test_the_features_section_validates_without_the_numba_kernels():
    code = ("import sys\n"
            "from step_viability.features.params import FeaturesParams\n"
            "FeaturesParams.model_validate({'series': ['Q3'], 'families': {'f': [\n"
            "    {'name': 'dfa', 'params': {'order': 2}}, {'name': 'quantile'}]}})\n"
            "print(','.join(m for m in ('numba', 'step_viability.features.advanced')\n"
            "               if m in sys.modules))")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            check=True)
    assert result.stdout.strip() == ""


def test_an_unknown_feature_fails_listing_the_available_ones():
    with pytest.raises(ValidationError) as error:
        _config({"mine": [{"name": "mean"}, {"name": "hurst"}]})
    message = str(error.value)
    assert "unknown feature 'hurst'" in message
    assert all(name in message for name in available_features())


@pytest.mark.parametrize(
    ("entry", "problem"),
    [
        (
            {"name": "quantile", "params": {"q": 1.5}},
            "parameter 'q': Input should be less than or equal to 1",
        ),
        ({"name": "quantile", "params": {"quantile": 0.1}}, "parameter 'quantile': Extra inputs"),
        (
            {"name": "tra", "params": {"lag": "5"}},
            "parameter 'lag': Input should be a valid integer",
        ),
        (
            {"name": "tra", "params": {"lag": 0}},
            "parameter 'lag': Input should be greater than or equal to 1",
        ),
        ({"name": "mean_crossings", "params": {"ties": "above"}}, "parameter 'ties'"),
        (
            {"name": "dfa", "params": {"windows": {"min": 1, "max_fraction": 0.1, "factor": 1.2}}},
            "parameter 'windows.min'",
        ),
        (
            {"name": "corr_dim", "params": {"radii": {"min": 0.4, "max": 0.41, "factor": 1.1}}},
            "max must be at least min * factor",
        ),
    ],
)
def test_a_bad_parameter_fails_naming_the_feature_and_the_parameter(entry, problem):
    with pytest.raises(ValidationError) as error:
        FeatureEntry.model_validate(entry)
    assert f"feature '{entry['name']}'" in str(error.value) and problem in str(error.value)


@pytest.mark.parametrize(
    ("section", "problem"),
    [
        ({"series": ["Q3"], "families": {"f": [{"name": "mean"}]}, "famlies": {}}, "famlies"),
        ({"series": ["Q3", "Q3"], "families": {"f": [{"name": "mean"}]}}, "more than once"),
        ({"series": [], "families": {"f": [{"name": "mean"}]}}, "series"),
        ({"series": ["Q3"], "families": {"f": []}}, "has no features"),
        ({"series": ["Q3"], "families": {"f": [{"name": "mean", "parms": {}}]}}, "parms"),
        (
            {
                "series": ["Q3"],
                "families": {"f": [{"name": "tra"}, {"name": "tra", "params": {"lag": 1}}]},
            },
            "twice",
        ),
        ({"series": ["Q3"], "families": {"a/b": [{"name": "mean"}]}}, "a/b"),
        ({"series": ["Q3"], "families": {"initial": [{"name": "mean"}]}},
         "family name 'initial' is the initial-state baseline's"),
    ],
)
def test_a_malformed_section_fails(section, problem):
    with pytest.raises(ValidationError) as error:
        FeaturesParams.model_validate(section)
    assert problem in str(error.value)


def test_an_unknown_family_fails_listing_the_families(feat_paper_config):
    with pytest.raises(
        FeatureConfigError, match="available families: statistical, temporal, advanced"
    ):
        plan_family(feat_paper_config, "spectral")


def test_labels_suffix_only_the_parameters_that_differ_between_namesakes():
    entries = [
        FeatureEntry(name="quantile", params={"q": 0.1}),
        FeatureEntry(name="quantile", params={"q": 0.9}),
        FeatureEntry(name="quantile", params={"q": 0.9, "method": "linear"}),
        FeatureEntry(name="dfa", params={"order": 2}),
        FeatureEntry(name="mean"),
    ]
    assert feature_labels(entries) == [
        "quantile_q0.1_methodhigher",
        "quantile_q0.9_methodhigher",
        "quantile_q0.9_methodlinear",
        "dfa",
        "mean",
    ]
    windows = [
        FeatureEntry(name="hurst_rs"),
        FeatureEntry(
            name="hurst_rs", params={"windows": {"min": 4, "max_fraction": 0.5, "factor": 1.5}}
        ),
    ]
    assert feature_labels(windows) == [
        "hurst_rs_windows-min8-max_fraction0.25-factor1.2",
        "hurst_rs_windows-min4-max_fraction0.5-factor1.5",
    ]


# --- extraction --------------------------------------------------------------------------------

LENGTHS = [400, 153, 400, 0, 7, 801, 153, 400, 1, 2]


@pytest.fixture(scope="module")
def feat_steps() -> dict[str, list[np.ndarray]]:
    steps = synthetic_steps(LENGTHS, seed=7)
    steps["CoM_y"][2] = np.full(400, 0.55)  # a constant series
    steps["PSW_x"][6][40] = np.nan  # a sample lost
    return steps


def _ragged(steps: dict[str, list[np.ndarray]]) -> dict[str, RaggedSeries]:
    return {name: RaggedSeries.from_arrays(arrays) for name, arrays in steps.items()}


@pytest.mark.parametrize("family", PAPER_FAMILIES)
def test_ragged_steps_give_what_each_step_gives_alone(feat_paper_config, feat_steps, family):
    plan = plan_family(feat_paper_config, family)
    together = extract_ragged(plan, _ragged(feat_steps))
    alone = np.vstack(
        [extract(plan, np.stack([feat_steps[s][i] for s in SERIES])) for i in range(len(LENGTHS))]
    )
    np.testing.assert_array_equal(together, alone)
    same_length = [i for i, n in enumerate(LENGTHS) if n == 400]
    batch = np.stack([np.stack([feat_steps[s][i] for s in SERIES]) for i in same_length])
    np.testing.assert_array_equal(extract(plan, batch), together[same_length])


def test_a_selection_computes_the_selected_columns_only(feat_paper_config, feat_steps):
    full = plan_family(feat_paper_config, "advanced")
    columns = ["PSW_x__dfa", "Q3__tra_lag5", "Q3__dfa"]
    selection = full.select(columns)
    assert selection.columns == tuple(columns)
    assert [task.label for task in selection.tasks] == ["tra_lag5", "dfa"]
    assert selection.tasks[0].on_series.tolist() == [True, False, False, False]
    expected = extract_ragged(full, _ragged(feat_steps))[
        :, [full.columns.index(c) for c in columns]
    ]
    np.testing.assert_array_equal(extract_ragged(selection, _ragged(feat_steps)), expected)
    with pytest.raises(FeatureConfigError, match="unknown columns"):
        full.select(["Q3__hurst"])


def test_undefined_features_are_nan_and_reported_with_their_step(feat_paper_config, feat_steps):
    step_ids = np.arange(10, 10 + len(LENGTHS))
    reports = {}
    for family in PAPER_FAMILIES:
        plan = plan_family(feat_paper_config, family)
        values = extract_ragged(plan, _ragged(feat_steps))
        reports |= not_computed(plan.columns, step_ids, values)
        assert np.isfinite(values[[0, 5]]).all()  # ordinary steps: everything defined
    # step 13 is empty: nothing can be computed, not even its length
    assert all(
        13 in reports[f"{s}__{label}"] for s in SERIES for label in ("mean", "length", "dfa")
    )
    # 7, 1 and 2 samples (steps 14, 18, 19): the averages without a term are undefined
    assert reports["Q3__tra_lag5"] == [13, 14, 18, 19] and reports["Q3__tra_lag1"] == [13, 18, 19]
    assert reports["Q3__hurst_rs"] == [13, 14, 18, 19]
    assert reports["Q3__mean_abs_change"] == [13, 18]
    assert reports["Q3__skewness"] == [13, 18]  # one sample is a constant series
    assert reports["Q3__mean"] == [13]
    # step 12's CoM_y is constant: shape statistics and exponents undefined, the rest defined
    assert 12 in reports["CoM_y__skewness"] and 12 in reports["CoM_y__corr_dim"]
    assert 12 not in reports["CoM_y__mean"] and 12 not in reports.get("CoM_y__variance", [])
    # step 16 lost a PSW_x sample: every PSW_x feature of that step, and nothing else
    assert all(16 in ids for column, ids in reports.items() if column.startswith("PSW_x__"))
    assert all(16 not in ids for column, ids in reports.items() if not column.startswith("PSW_x__"))


# --- stage -------------------------------------------------------------------------------------


@pytest.fixture
def stage_workspace(tmp_path, monkeypatch):
    """Run the stage from a throw-away workspace (a dvc.yaml stub), so its MLflow run goes
    to that workspace's store, not to the repository's."""
    (tmp_path / "dvc.yaml").write_text("stages: {}\n")
    monkeypatch.chdir(tmp_path)
    for key in [k for k in os.environ if k.startswith(("MLFLOW_", "DVC_"))]:
        monkeypatch.delenv(key)
    return tmp_path


def _stage():
    spec = importlib.util.spec_from_file_location("featurize", REPO / "stages" / "featurize.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _write_step_table(path: Path, steps: dict[str, list[np.ndarray]], ids: list[int]) -> None:
    columns = {
        "condition_id": pa.array(ids, pa.int64()),
        "label": pa.array([i % 2 for i in ids], pa.int8()),
        **{
            name: pa.array([a.tolist() for a in arrays], pa.list_(pa.float64()))
            for name, arrays in steps.items()
            if name != "PSW_y"
        },
        # a missing (null) series in the second step
        "PSW_y": pa.array(
            [None] + [a.tolist() for a in steps["PSW_y"][1:]], pa.list_(pa.float64())
        ),
        "Q1": pa.array([[0.0]] * len(ids), pa.list_(pa.float64())),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.table(columns), path)


def test_stage_writes_a_sorted_table_and_its_report_identically_on_rerun(stage_workspace,
                                                                        feat_steps):
    tmp_path = stage_workspace
    ids = [17, 3, 12, 8, 5, 1, 30, 2, 40, 9]
    first, second = Layout(tmp_path / "first"), Layout(tmp_path / "second")
    args = ["--family", "advanced", "--params", str(REPO / "params.yaml")]
    for layout in (first, second):
        _write_step_table(layout.steps, feat_steps, ids)
        _stage().main([*args, "--root", str(layout.root)])
    for path in (first.features("advanced"), first.feature_issues("advanced")):
        assert path.read_bytes() == (second.root / path.relative_to(first.root)).read_bytes()

    table = pq.read_table(first.features("advanced"))
    assert table.column_names[:4] == ["condition_id", "label", "Q3__tra_lag1", "Q3__tra_lag5"]
    assert table.num_columns == 2 + 28
    assert table["condition_id"].to_pylist() == sorted(ids)
    assert table.schema.field("label").type == pa.int8()
    by_id = {step_id: i for i, step_id in enumerate(ids)}
    stored = feat_steps | {"PSW_y": [np.empty(0), *feat_steps["PSW_y"][1:]]}
    expected = extract_ragged(
        plan_family(load_params(REPO / "params.yaml").features, "advanced"), _ragged(stored)
    )
    np.testing.assert_array_equal(
        np.column_stack([table[c].to_numpy() for c in table.column_names[2:]]),
        expected[[by_id[i] for i in sorted(ids)]],
    )
    definition = json.loads(table.schema.metadata[METADATA_KEY])
    assert definition["features"][4] == {
        "label": "corr_dim",
        "name": "corr_dim",
        "params": {"emb_dim": 2, "lag": 1, "radii": {"min": 0.1, "max": 0.5, "factor": 1.03}},
    }
    issues = json.loads(first.feature_issues("advanced").read_text())
    assert issues["n_steps"] == 10
    # the empty step (8), the 7-, 1- and 2-sample steps (5, 40, 9)
    assert issues["not_computed"]["Q3__tra_lag5"] == [5, 8, 9, 40]
    assert issues["not_computed"]["PSW_y__c3_lag1"] == [8, 9, 17, 40]  # 17: its PSW_y is null


def test_stage_fails_on_a_bad_config_before_reading_any_step(stage_workspace, capsys):
    tmp_path = stage_workspace
    params = yaml.safe_load((REPO / "params.yaml").read_text())
    params["features"]["families"]["advanced"][0]["params"] = {"lag": -1}
    (tmp_path / "params.yaml").write_text(yaml.safe_dump(params))
    args = ["--params", str(tmp_path / "params.yaml"), "--root", str(tmp_path)]  # no steps
    with pytest.raises(SystemExit) as stopped:
        _stage().main(["--family", "advanced", *args])
    assert stopped.value.code == 2
    assert "feature 'tra': parameter 'lag'" in capsys.readouterr().err
    with pytest.raises(SystemExit) as stopped:
        _stage().main(["--family", "nonexistent", "--params", str(REPO / "params.yaml")])
    assert stopped.value.code == 2 and "unknown family 'nonexistent'" in capsys.readouterr().err
    assert not (tmp_path / "mlflow.db").exists()  # nothing was started
    with pytest.raises(FeatureConfigError, match="missing columns"):
        steps = Layout(tmp_path).steps
        steps.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.table({"condition_id": [1], "label": pa.array([1], pa.int8())}), steps)
        _stage().main(["--family", "statistical", "--params", str(REPO / "params.yaml"),
                       "--root", str(tmp_path)])


def test_stage_is_an_mlflow_run_with_the_family_and_its_counts(stage_workspace, feat_steps):
    tmp_path = stage_workspace
    ids = list(range(1, 11))
    layout = Layout(tmp_path)
    _write_step_table(layout.steps, feat_steps, ids)
    _stage().main(["--family", "statistical", "--params", str(REPO / "params.yaml"),
                   "--root", str(tmp_path)])
    record = RunRecord.read(tmp_path / "reports" / "runs" / "featurize@statistical.json")
    run = MlflowClient(tracking_uri(tmp_path)).get_run(record.run_id)
    assert run.data.tags["stage"] == "featurize@statistical"
    assert run.data.params["features.quantile.q"] == "0.1"
    assert run.data.params["features.quantile.method"] == "higher"
    assert run.data.metrics["n_steps"] == 10 and run.data.metrics["n_columns"] == 28
    issues = json.loads(layout.feature_issues("statistical").read_text())
    assert run.data.metrics["n_undefined_values"] == sum(map(len, issues["not_computed"].values()))
