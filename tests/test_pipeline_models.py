"""The modeling stages end to end — baseline, train@, importance@, ablate@, tune@<family>,
report — on a
tiny synthetic workspace: step table and feature tables shaped like the real ones, small
forests, MLflow in a SQLite store of the workspace. Checks the declared DVC outputs, the 8
metrics everywhere, the metrics against scikit-learn on the stored out-of-fold predictions,
the MLflow run tree, the report and its figures, and reruns giving identical bytes."""

from __future__ import annotations

import hashlib
import importlib.util
import json
import math
import os
import re
import subprocess
import sys
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import yaml
from mlflow import MlflowClient
from sklearn.metrics import (
    average_precision_score,
    balanced_accuracy_score,
    confusion_matrix,
    f1_score,
    precision_score,
    recall_score,
    roc_auc_score,
)

from conftest import VENV_BIN, make_workspace, ran_stages, run_dvc
from step_viability.dataset.schema import INITIAL_STATE_COLUMNS
from step_viability.modeling.params import (
    IMPORTANCE_METHODS,
    METRIC_NAMES,
    ForestParams,
)
from step_viability.paths import PathTable
from step_viability.persistence import load_model
from step_viability.report import findings, markdown, paper
from step_viability.report.inputs import load_inputs
from step_viability.report.leakage import (
    leak_scores,
    plan_exceedance,
    plan_exceedance_summary,
    trunk_start_summary,
)
from step_viability.report.stick import PLANNED_STEP_CHANNELS
from step_viability.tracking.runs import RunRecord
from step_viability.tracking.store import tracking_uri
from step_viability.workspace import write_json

REPO = Path(__file__).resolve().parents[1]
FAMILIES = ("statistical", "temporal", "advanced")
NAMES = (*FAMILIES, "initial")
SERIES = ("Q3", "CoM_y", "PSW_x", "PSW_y")
N_PER_CLASS = 30
NAN_COLUMN = "PSW_y__f2"          # one NaN: the column must go, the rows must stay
ARMS = (*IMPORTANCE_METHODS, "pca")
N_TRIALS, N_SPLITS = 3, 5
MODELING_OVERRIDES = {
    "model": {"n_estimators": 12},
    "importance": {"permutation_repeats": 2, "shap_sample_size": 20, "top_k": 5},
    "ablation": {"k": 3},
    "tuning": {"n_trials": N_TRIALS, "n_startup_trials": 2, "search_trees": 5, "inner_splits": 2,
               "bootstrap": 200, "search_space": {"max_depth": [2, 8]}},
}


def load_stage(name: str) -> ModuleType:
    """``stages/<name>.py`` as a module (the stages are scripts, not a package)."""
    spec = importlib.util.spec_from_file_location(f"stage_{name}", REPO / "stages" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def write_params(workspace: Path, overrides: dict[str, Any]) -> Path:
    """The repository's params.yaml with ``overrides`` replacing whole sections."""
    params = yaml.safe_load((REPO / "params.yaml").read_text())
    for section, values in overrides.items():
        params[section] = {**params.get(section, {}), **values}
    path = workspace / "params.yaml"
    path.write_text(yaml.safe_dump(params, sort_keys=False))
    return path


def synthetic_workspace(root: Path, overrides: dict[str, Any]) -> PathTable:
    """A workspace (a dvc.yaml stub unless present, params.yaml) with data/steps.parquet and
    the three feature tables: 30 stable and 30 unstable steps whose label depends mostly on
    the trunk (Q3) and then the swing foot (PSW_x)."""
    root.mkdir(parents=True, exist_ok=True)
    if not (root / "dvc.yaml").exists():
        (root / "dvc.yaml").write_text("stages: {}\n")
    write_params(root, overrides)
    layout = PathTable(root)
    rng = np.random.default_rng(7)
    n = 2 * N_PER_CLASS
    condition_id = np.sort(rng.choice(10_000, n, replace=False)).astype(np.int64)
    label = np.repeat([0, 1], N_PER_CLASS)[rng.permutation(n)].astype(np.int8)
    lean = np.where(label == 1, -1.0, 1.0) + rng.normal(0, 0.8, n)
    reach = np.where(label == 1, 1.0, -1.0) + rng.normal(0, 1.5, n)

    steps = {"condition_id": condition_id, "label": label,
             "margin": np.where(label == 1, -1, 1) * rng.uniform(0.001, 0.05, n)}
    steps |= {c: rng.normal(0, 0.3, n) + (0.2 * lean if c == "S1_Q3" else 0)
              for c in INITIAL_STATE_COLUMNS}
    lengths = rng.integers(150, 300, n)
    channels: dict[str, list[np.ndarray]] = {c: [] for c in PLANNED_STEP_CHANNELS}
    for i, length in enumerate(lengths):
        t = np.linspace(0, 1, length)
        q = {"Q1": 0.25 - 0.5 * t, "Q2": 0.1 - 0.3 * t, "Q3": -0.1 * lean[i] * t,
             "Q4": -0.2 + 0.5 * t, "Q5": -0.4 + 0.6 * t}
        for name, values in q.items():
            channels[name].append(values)
        channels["CoM_x"].append(-0.1 + 0.2 * t)
        channels["CoM_y"].append(0.55 - 0.02 * (t - 0.5) ** 2)
        channels["PSW_x"].append(-0.15 + (0.3 + 0.03 * reach[i]) * t)
        channels["PSW_y"].append(0.04 * np.sin(np.pi * t))
        channels["CP_x"].append(-0.05 + (0.25 + 0.05 * lean[i]) * t)
    table = pa.table({**steps, **{c: pa.array(v, pa.list_(pa.float64()))
                                  for c, v in channels.items()}})
    layout.steps.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, layout.steps)

    weights = {"Q3": lean, "PSW_x": reach, "CoM_y": rng.normal(size=n), "PSW_y": rng.normal(size=n)}
    for f, family in enumerate(FAMILIES):
        columns = {"condition_id": condition_id, "label": label}
        for series in SERIES:
            for j in range(3):
                columns[f"{series}__f{j}"] = (weights[series] * (1 + 0.3 * j)
                                              + rng.normal(0, 0.5 + 0.2 * f, n))
        columns[NAN_COLUMN] = columns[NAN_COLUMN].copy()
        columns[NAN_COLUMN][3] = np.nan
        path = layout.features(family)
        path.parent.mkdir(parents=True, exist_ok=True)
        pq.write_table(pa.table(columns), path)
    return layout


def run_stages(layout: PathTable, stages: dict[str, list[list[str]]]) -> None:
    for name, argvs in stages.items():
        module = load_stage(name)
        for argv in argvs:
            module.main([*argv, "--root", str(layout.root),
                         "--params", str(layout.root / "params.yaml")])


PER_FAMILY_STAGES = ("importance", "ablate", "tune")
ALL_STAGES = {"train": [["--family", name] for name in NAMES],
              **{stage: [["--family", f] for f in FAMILIES] for stage in PER_FAMILY_STAGES},
              "report": [[]]}


@pytest.fixture(scope="module")
def workspace(tmp_path_factory: pytest.TempPathFactory) -> Iterator[PathTable]:
    """The workspace after every modeling stage ran once, in process, from its directory
    (so the MLflow store is the workspace's ``mlflow.db``)."""
    root = tmp_path_factory.mktemp("pipeline") / "ws"
    layout = synthetic_workspace(root, MODELING_OVERRIDES)
    with pytest.MonkeyPatch.context() as patch:
        patch.chdir(root)
        for key in [k for k in os.environ if k.startswith(("MLFLOW_", "DVC_"))]:
            patch.delenv(key)
        run_stages(layout, ALL_STAGES)
        yield layout


# --- outputs -------------------------------------------------------------------------------


def declared_outputs() -> dict[str, list[str]]:
    """Per modeling stage (MLflow run name → the paths dvc.yaml declares as outs,
    metrics and plots), the per-family stages expanded over this workspace's families."""
    stages = yaml.safe_load((REPO / "dvc.yaml").read_text())["stages"]

    def paths(body: dict[str, Any], key: str = "") -> list[str]:
        entries = [e for kind in ("outs", "metrics", "plots") for e in body.get(kind, [])]
        names = [next(iter(e)) if isinstance(e, dict) else e for e in entries]
        return [name.replace("${key}", key).replace("${reports}", "reports") for name in names]

    declared = {f"{stage}@{key}": paths(stages[stage]["do"], key)
                for stage in ("train", *PER_FAMILY_STAGES) for key in FAMILIES}
    declared |= {"train@initial": paths(stages["baseline"]), "report": paths(stages["report"])}
    return declared


def test_dvc_yaml_runs_every_family_of_params_yaml() -> None:
    """Every per-family stage iterates over params.yaml's ``features.families`` itself (so a
    family added there gets them all), and the baseline is its own stage."""
    stages = yaml.safe_load((REPO / "dvc.yaml").read_text())["stages"]
    for stage in ("featurize", "train", *PER_FAMILY_STAGES):
        assert stages[stage]["foreach"] == "${features.families}", stage
        assert "--family ${key}" in stages[stage]["do"]["cmd"] or stage == "featurize"
    assert "--family initial" in stages["baseline"]["cmd"]
    # tune reads all of model: the default forest it is compared with grows model's trees
    assert "model" in stages["tune"]["do"]["params"]


def test_a_family_named_like_the_baseline_stops_dvc_before_work(tmp_path: Path) -> None:
    """``initial`` as a family: DVC refuses the pipeline before any stage runs (train@initial
    and baseline would write the same files); the params check says why when a stage is run
    by hand (tests/test_features_pipeline.py)."""
    params = yaml.safe_load((REPO / "params.yaml").read_text())
    params["features"]["families"]["initial"] = [{"name": "mean"}]
    root = make_workspace(tmp_path / "repo", params)  # holds .dvc/config
    result = subprocess.run([str(VENV_BIN / "dvc"), "repro", "--dry"], cwd=root,
                            capture_output=True, text=True)
    assert result.returncode != 0
    assert "reports/oof/initial.csv" in result.stderr and "baseline" in result.stderr


def test_every_declared_output_exists(workspace: PathTable) -> None:
    declared = declared_outputs()
    missing = [p for paths in declared.values() for p in paths
               if not (workspace.root / p).exists()]
    assert not missing
    for stage in declared:
        record = RunRecord.read(workspace.run_record(stage))
        assert record.stage == stage


def test_metrics_files_hold_the_8_metrics_for_every_model(workspace: PathTable) -> None:
    for name in NAMES:
        record = json.loads(workspace.metrics(name).read_text())
        assert set(record["metrics"]) == set(METRIC_NAMES)
        assert all(math.isfinite(v) for v in record["metrics"].values())
        assert set(record["folds"]) == {f"fold_{k}" for k in range(N_SPLITS)}
        assert all(set(fold) == set(METRIC_NAMES) for fold in record["folds"].values())
    for family in FAMILIES:
        ablation = json.loads(workspace.ablation_metrics(family).read_text())
        assert ablation["family"] == family and set(ablation["arms"]) == set(ARMS)
        assert all(set(m) == set(METRIC_NAMES) and all(math.isfinite(v) for v in m.values())
                   for m in ablation["arms"].values())
        tuning = json.loads(workspace.tuning(family).read_text(),
                            parse_constant=lambda name: pytest.fail(
                                f"the tuning file holds the non-standard JSON constant {name}"))
        assert tuning["family"] == family and not tuning["skipped"]
        assert set(tuning["result"]["nested"]["metrics"]) == set(METRIC_NAMES)
        assert len(tuning["result"]["trials"]) == (N_SPLITS + 1) * N_TRIALS


def sklearn_metrics(y_true: np.ndarray, p_stable: np.ndarray) -> dict[str, float]:
    """The 8 metrics by scikit-learn's functions (predicted stable iff p_stable > 0.5)."""
    y_pred = (p_stable > 0.5).astype(int)
    tn, fp, fn, tp = confusion_matrix(y_true, y_pred, labels=[0, 1]).ravel()
    return {
        "balanced_accuracy": balanced_accuracy_score(y_true, y_pred),
        "precision": precision_score(y_true, y_pred, zero_division=0),
        "recall": recall_score(y_true, y_pred, zero_division=0),
        "f1": f1_score(y_true, y_pred, zero_division=0),
        "specificity": tn / (tn + fp),
        "npv": tn / (tn + fn) if tn + fn else 0.0,
        "roc_auc": roc_auc_score(y_true, p_stable),
        "average_precision": average_precision_score(y_true, p_stable),
    }


def assert_metrics_match(stored: dict[str, float], oof: pd.DataFrame) -> None:
    expected = sklearn_metrics(oof["y_true"].to_numpy(), oof["p_stable"].to_numpy())
    for name in METRIC_NAMES:
        assert stored[name] == pytest.approx(expected[name], abs=1e-12), name


def test_metrics_equal_sklearn_on_the_stored_out_of_fold_predictions(workspace: PathTable) -> None:
    for name in NAMES:
        oof = pd.read_csv(workspace.oof(name))
        record = json.loads(workspace.metrics(name).read_text())
        assert len(oof) == 2 * N_PER_CLASS and oof["row_id"].is_unique
        assert_metrics_match(record["metrics"], oof)
        for fold, rows in oof.groupby("fold"):
            assert_metrics_match(record["folds"][f"fold_{fold}"], rows)
        roc = pd.read_csv(workspace.roc(name))
        assert np.trapezoid(roc["tpr"], roc["fpr"]) == pytest.approx(record["metrics"]["roc_auc"])
    for family in FAMILIES:
        arms = json.loads(workspace.ablation_metrics(family).read_text())["arms"]
        oof = pd.read_csv(workspace.ablation_oof(family))
        assert set(oof["family"]) == {family}
        for arm, rows in oof.groupby("arm"):
            assert_metrics_match(arms[arm], rows)


def test_non_finite_column_is_dropped_and_no_row_is(workspace: PathTable) -> None:
    for family in FAMILIES:
        data = json.loads(workspace.metrics(family).read_text())["data"]
        assert data["dropped_columns"] == {NAN_COLUMN: 1}
        assert data["n_rows"] == 2 * N_PER_CLASS and data["n_features"] == 11
    assert json.loads(workspace.metrics("initial").read_text())["data"]["n_features"] == 10


def test_saved_forest_reproduces_its_training_predictions(workspace: PathTable) -> None:
    model = load_model(workspace.model("initial"))
    table = pq.read_table(workspace.steps, columns=["condition_id", *INITIAL_STATE_COLUMNS])
    X = table.to_pandas().sort_values("condition_id").set_index("condition_id")
    assert list(model.feature_names_in_) == list(INITIAL_STATE_COLUMNS)
    assert model.predict_proba(X).shape == (2 * N_PER_CLASS, 2)


# --- MLflow --------------------------------------------------------------------------------


def test_mlflow_parent_holds_every_stage_and_children_with_the_8_metrics(
        workspace: PathTable) -> None:
    client = MlflowClient(tracking_uri(workspace.root))
    experiment = client.get_experiment_by_name("step-viability")
    runs = client.search_runs([experiment.experiment_id], max_results=5000)
    by_kind: dict[str, list] = {}
    for run in runs:
        by_kind.setdefault(run.data.tags.get("run_kind"), []).append(run)
    assert len(by_kind["pipeline"]) == 1
    parent = by_kind["pipeline"][0].info.run_id
    stages = {run.data.tags["stage"]: run for run in by_kind["stage"]}
    assert set(stages) == set(declared_outputs())
    assert all(run.data.tags["mlflow.parentRunId"] == parent for run in stages.values())
    for stage, run in stages.items():
        assert RunRecord.read(workspace.run_record(stage)).run_id == run.info.run_id
        assert run.info.status == "FINISHED"

    children: dict[str, list] = {}
    for run in by_kind["child"]:
        children.setdefault(run.data.tags["mlflow.parentRunId"], []).append(run)

    def with_8_metrics(run) -> bool:
        return set(METRIC_NAMES) <= set(run.data.metrics)

    # children only where a run is a model of its own: the ablation arms
    assert set(children) == {stages[f"ablate@{f}"].info.run_id for f in FAMILIES}
    ablation_arms = [c for f in FAMILIES for c in children[stages[f"ablate@{f}"].info.run_id]]
    assert sorted(c.info.run_name for c in ablation_arms) == sorted(
        f"ablate@{f}/{arm}" for f in FAMILIES for arm in ARMS)
    model_runs = [run for name, run in stages.items()
                  if name.startswith(("train@", "importance@", "tune@"))] + ablation_arms
    assert len(model_runs) == len(NAMES) + 2 * len(FAMILIES) + len(ablation_arms)
    assert all(with_8_metrics(run) for run in model_runs)
    assert all(run.data.params["family"] in NAMES for run in model_runs)
    # every run that fits a forest says which: the arms compare with train@ in mlflow ui
    forest_keys = {f"model.{key}" for key in ForestParams.model_fields}
    for run in [stages["train@statistical"], *ablation_arms]:
        assert forest_keys <= set(run.data.params), run.info.run_name
        assert run.data.params["model.n_estimators"] == "12"
    assert len(set(run.info.run_name for run in runs)) == len(runs)  # names do not repeat
    train_stage = stages["train@statistical"]
    assert {train_stage.data.metrics[m] for m in METRIC_NAMES} == set(
        json.loads(workspace.metrics("statistical").read_text())["metrics"].values())
    folds = json.loads(workspace.metrics("statistical").read_text())["folds"]
    history = client.get_metric_history(train_stage.info.run_id, "fold.roc_auc")
    assert sorted((m.step, m.value) for m in history) == [
        (k, folds[f"fold_{k}"]["roc_auc"]) for k in range(N_SPLITS)]
    for family in FAMILIES:
        tune_run = stages[f"tune@{family}"]
        result = json.loads(workspace.tuning(family).read_text())["result"]
        best = result["best_params"]
        # the tuned forest: model with the search's best, and model's trees (not searched)
        assert tune_run.data.params["model.max_depth"] == str(best["max_depth"])
        assert "n_estimators" not in best
        assert tune_run.data.params["model.n_estimators"] == "12"
        assert train_stage.data.params["model.n_estimators"] == "12"
        low, high = (tune_run.data.metrics[f"gain.roc_auc_ci95_{end}"] for end in ("low", "high"))
        assert low <= tune_run.data.metrics["gain.roc_auc"] <= high
        # every completed trial is a step of its study's metric; a pruned one has no score
        for study in [f"outer_{k}" for k in range(N_SPLITS)] + ["all rows"]:
            trials = [t for t in result["trials"] if t["study"] == study]
            assert sorted(t["trial"] for t in trials) == list(range(N_TRIALS)), study
            steps = client.get_metric_history(tune_run.info.run_id,
                                              f"inner_score.{study.replace(' ', '_')}")
            assert sorted(m.step for m in steps) == [t["trial"] for t in trials
                                                     if not t["pruned"]], study
        assert "percent.mdi.Q3" in stages[f"importance@{family}"].data.metrics
    artifacts = {a.path for a in client.list_artifacts(stages["report"].info.run_id, "figures")}
    assert "figures/roc_families.png" in artifacts


# --- report --------------------------------------------------------------------------------

EXPECTED_FIGURES = {"roc_families.png", "roc_ablation.png", "importance_by_series.png",
                    "importance_top_features.png", "shap_summary.png", "planned_steps.png",
                    "tuning_trials.png"}


def test_report_and_every_figure_exist(workspace: PathTable) -> None:
    text = workspace.report.read_text()
    linked = set(re.findall(r"\]\(figures/([\w.-]+)\)", text))
    assert linked == EXPECTED_FIGURES
    for name in linked:
        assert (workspace.figures_dir / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "transcription error" in text
    assert "Not available" in text  # no dataset reports in this workspace
    for heading in ("## Dataset", "## Classifiers (paper Table 2", "## Feature importance",
                    "## Top-3 and PCA-3", "## Hyper-parameter tuning", "## Planned steps",
                    "## PSV solver time"):
        assert heading in text


def test_report_states_the_conclusions_computed_from_the_metrics(workspace: PathTable) -> None:
    text = workspace.report.read_text()
    baseline = json.loads(workspace.metrics("initial").read_text())["metrics"]
    for family in FAMILIES:
        ours = json.loads(workspace.metrics(family).read_text())["metrics"]
        beats = all(ours[m] > baseline[m] for m in ("roc_auc", "balanced_accuracy"))
        verb = "beats" if beats else "does **not** beat"
        assert (f"**{family}** {verb} the initial-condition baseline: ROC AUC "
                f"{ours['roc_auc']:.4f} vs {baseline['roc_auc']:.4f}") in text
    ablation = {f: json.loads(workspace.ablation_metrics(f).read_text())["arms"]
                for f in FAMILIES}
    n_beat = sum(all(arms[a][m] > arms["pca"][m] for m in ("roc_auc", "balanced_accuracy"))
                 for arms in ablation.values() for a in arms if a != "pca")
    assert f"{n_beat} of {len(FAMILIES) * len(IMPORTANCE_METHODS)} (family, method)" in text
    # tuning: the gain of each family and the answer follow from the gains' intervals
    gains = {f: json.loads(workspace.tuning(f).read_text())["result"]["gain_over_default"]
             ["roc_auc"] for f in FAMILIES}
    for family, gain in gains.items():
        low, high = gain["gain_ci95"]
        assert f"| {family} | {gain['default']:.4f} | {gain['tuned']:.4f} | " \
               f"{gain['gain']:+.4f} | [{low:+.4f}, {high:+.4f}] |" in text
    paying = [f for f, gain in gains.items() if gain["gain_ci95"][0] > 0]
    assert (f"For {len(paying)} of {len(FAMILIES)} families" if paying
            else "**Does tuning pay?** No:") in text
    found = json.loads(workspace.findings.read_text())
    importance = pd.DataFrame([row for f in FAMILIES for row in json.loads(
        workspace.importance(f).read_text())["by_series"]])
    mean = importance.groupby("series")["percent"].sum() / importance.groupby(
        ["family", "method"]).ngroups
    assert found["dominant_series"]["overall"][0]["series"] == mean.idxmax()
    assert mean.idxmax() == "Q3"  # the synthetic label is driven by Q3 first
    # the three conclusions, answered at the top, agree with the sections below
    every_family = all(found["families_vs_baseline"][f]["beats"] for f in FAMILIES)
    every_pair = n_beat == len(FAMILIES) * len(IMPORTANCE_METHODS)
    top_two = found["dominant_series"]["top_two_match_paper"]
    conclusions = text[text.index("## The paper's three conclusions"):text.index("## Dataset")]
    rows = [line.split(" | ")[1] for line in conclusions.splitlines()
            if line.startswith("| ") and " | " in line][1:]
    assert rows == [("yes" if holds else "**no**") for holds in (every_family, every_pair,
                                                                  top_two)]
    # every ROC AUC more than 0.03 from the paper's is listed, and no other
    listed = text[text.index("## ROC AUC differences from the paper"):]
    listed = listed[:listed.index("\n## ")]
    for family in FAMILIES:
        ours = json.loads(workspace.metrics(family).read_text())["metrics"]["roc_auc"]
        line = f"| Table 2, {family} | {ours:.4f} | {paper.TABLE2[family]['roc_auc']:.4f} |"
        assert (line in listed) == (abs(ours - paper.TABLE2[family]["roc_auc"]) > 0.03)
        for arm, values in paper.TABLE3[family].items():
            theirs, mine = values["roc_auc"], ablation[family][arm]["roc_auc"]
            assert (f"| {mine:.4f} | {theirs:.4f} |" in listed) == (abs(mine - theirs) > 0.03)


def test_report_scores_the_oof_predictions_again_on_the_steps_starting_inside_the_trunk_range(
        workspace: PathTable) -> None:
    found = json.loads(workspace.findings.read_text())["trunk_start"]
    steps = pq.read_table(workspace.steps, columns=["condition_id", "S1_Q3"]).to_pandas()
    lo, hi = found["trunk_range"]
    inside = set(steps.loc[steps["S1_Q3"].between(lo, hi), "condition_id"])
    assert found["n_inside"] == len(inside)
    for name in NAMES:
        oof = pd.read_csv(workspace.oof(name))
        metrics = json.loads(workspace.metrics(name).read_text())["metrics"]
        assert found["roc_auc"][name]["all"] == pytest.approx(metrics["roc_auc"], abs=1e-12)
        kept = oof[oof["row_id"].isin(inside)]
        assert found["roc_auc"][name]["inside"] == pytest.approx(
            roc_auc_score(kept["y_true"], kept["p_stable"]), abs=1e-12)
    section = workspace.report.read_text()
    section = section[section.index("### Steps that start with the trunk outside"):]
    assert f"| statistical | {found['roc_auc']['statistical']['all']:.4f} | " in section


def test_report_scores_the_planned_series_crossing_of_the_posture_bounds(
        workspace: PathTable) -> None:
    found = json.loads(workspace.findings.read_text())["plan_exceedance"]
    steps = pq.read_table(workspace.steps, columns=["label", "Q3", "CoM_y"]).to_pandas()
    lo, hi = -math.pi / 4, math.pi / 4  # params.yaml's psv.trunk_range, 0.231 m its floor
    e = [max(np.max(q) - hi, lo - np.min(q), 0.231 - np.min(c))
         for q, c in zip(steps["Q3"], steps["CoM_y"], strict=True)]
    assert found["roc_auc"]["all"] == pytest.approx(
        roc_auc_score(steps["label"], -np.array(e)), abs=1e-6)
    text = workspace.report.read_text()
    assert f"−e reaches ROC AUC {found['roc_auc']['all']:.4f} on all steps" in text


def test_champion_section_names_the_registry_uri_it_is_given() -> None:
    champion = {"rule": "best_top_k", "champion": "statistical/top-mdi", "n_folds": 5,
                "candidates": [{"candidate": "statistical/top-mdi", "champion": True,
                                "roc_auc": 0.9, "n_features": 5, "sensors": ["Q3"],
                                "eligible": True}],
                "folds_using_each_feature": {"Q3__mean": 5},
                "operating_point": {"threshold": 0.3, "target_specificity": 0.95,
                                    "specificity": 0.96, "recall": 0.8, "precision": 0.9,
                                    "n_false_stable": 3}}
    text = markdown.champion_section(champion, "models:/step-viability@champion-paper")
    assert "Served as `models:/step-viability@champion-paper`" in text
    assert "@champion`" not in text


def test_plan_exceedance_is_the_largest_crossing_of_a_posture_bound() -> None:
    assert plan_exceedance([0.0, 0.9], [0.3, 0.4], (-0.8, 0.8), 0.25) == pytest.approx(0.1)
    assert plan_exceedance([-0.85, 0.1], [0.3, 0.4], (-0.8, 0.8), 0.25) == pytest.approx(0.05)
    assert plan_exceedance([0.0, 0.9], [0.1, 0.4], (-0.8, 0.8), 0.25) == pytest.approx(0.15)
    # inside: the largest of the three (negative) distances to a bound
    assert plan_exceedance([-0.5, 0.7], [0.3, 0.4], (-0.8, 0.8), 0.25) == pytest.approx(-0.05)


def test_plan_exceedance_summary_scores_minus_e_as_a_classifier() -> None:
    inside_q3, crossing_q3 = [0.0, 0.2], [0.0, 1.0]
    steps = pd.DataFrame({"condition_id": [1, 2, 3, 4], "label": [1, 1, 0, 0],
                          "S1_Q3": [0.0, 0.0, 0.0, 1.0],
                          "Q3": [inside_q3, [0.0, 0.9], crossing_q3, crossing_q3],
                          "CoM_y": [[0.3, 0.3], [0.3, 0.3], [0.3, 0.3], [0.3, 0.3]]})
    found = plan_exceedance_summary(steps, (-0.8, 0.8), 0.25)
    # stable e = −0.05, 0.1 against unstable e = 0.2, 0.2: every pair ranked right
    assert found["roc_auc"] == pytest.approx({"all": 1.0, "inside": 1.0})
    assert found["per_class"]["stable"]["share_crossing"] == 0.5
    assert found["per_class"]["unstable"]["quantiles"]["q50"] == pytest.approx(0.2)
    # every series two samples long: the length tells nothing
    assert found["length_roc_auc"] == 0.5
    steps.loc[1, "Q3"] = [0.0, 1.5]  # a stable plan crossing further than both unstable
    assert plan_exceedance_summary(steps, (-0.8, 0.8), 0.25)["roc_auc"]["all"] == 0.5
    # the stable steps shorter than the unstable: the length is oriented, so 1 either way
    steps["Q3"] = [[0.0] * 3, [0.0] * 4, [0.0] * 6, [0.0] * 5]
    assert plan_exceedance_summary(steps, (-0.8, 0.8), 0.25)["length_roc_auc"] == 1.0
    steps["Q3"] = steps["Q3"][::-1].to_list()
    assert plan_exceedance_summary(steps, (-0.8, 0.8), 0.25)["length_roc_auc"] == 1.0


def test_leak_scores_set_every_model_beside_the_untrained_scores() -> None:
    exceedance = {"roc_auc": {"all": 0.91, "inside": 0.9}, "length_roc_auc": 0.7}
    found = leak_scores(exceedance, {"initial": 0.8, "temporal": 0.95, "advanced": 0.85},
                        "initial", 0)
    assert found["scores"] == {"crossing": 0.91, "length": 0.7, "initial_state": 0.8}
    assert not found["crossing_within_rule"] and found["n_balanced_outside_domain"] == 0
    assert set(found["models"]) == {"temporal", "advanced"}
    assert found["models"]["advanced"]["gap_vs_crossing"] == pytest.approx(-0.06)
    assert found["models"]["temporal"]["gap_vs_initial_state"] == pytest.approx(0.15)
    exceedance["roc_auc"]["all"] = 0.90  # at the rule's bound: within it
    assert leak_scores(exceedance, {"initial": 0.8}, "initial", None)["crossing_within_rule"]


def test_trunk_start_summary_drops_the_steps_outside_the_closed_range() -> None:
    steps = pd.DataFrame({"condition_id": [1, 2, 3, 4, 5, 6],
                          "S1_Q3": [-0.9, 0.5, -0.5, 0.1, 0.2, 0.6],
                          "label": [0, 1, 0, 1, 0, 0]})
    y = steps["label"].to_numpy()
    family = pd.DataFrame({"row_id": [6, 5, 4, 3, 2, 1], "y_true": y[::-1],
                           "p_stable": [0.2, 0.3, 0.8, 0.7, 0.6, 0.1]})
    initial = family.assign(p_stable=[0.1, 0.6, 0.9, 0.2, 0.7, 0.05])
    found = trunk_start_summary(steps, {"fam": family, "initial": initial}, (-0.5, 0.5),
                                "initial")
    assert found["n_inside"] == 4 and found["n_outside"] == {"stable": 0, "unstable": 2}
    assert found["outside_share_of_unstable"] == 0.5
    # inside: stable {0.6, 0.8} against unstable {0.7, 0.3}; all: also against {0.1, 0.2}
    assert found["roc_auc"]["fam"] == pytest.approx({"all": 7 / 8, "inside": 3 / 4})
    assert found["roc_auc"]["initial"] == pytest.approx({"all": 1.0, "inside": 1.0})
    assert not found["families_vs_baseline_inside"]["fam"]["beats"]
    assert found["families_vs_baseline_inside"]["fam"]["delta_roc_auc"] == pytest.approx(-0.25)
    with pytest.raises(ValueError, match="'fam' are not of the steps"):
        trunk_start_summary(steps, {"fam": family.iloc[1:]}, (-0.5, 0.5), "initial")


def digest(paths: list[Path]) -> dict[str, str]:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in paths}


def test_rerun_gives_identical_bytes(workspace: PathTable) -> None:
    outputs = [workspace.oof("initial"), workspace.metrics("initial"), workspace.roc("initial"),
               workspace.report, workspace.findings, *sorted(workspace.figures_dir.iterdir())]
    before = digest(outputs)
    with pytest.MonkeyPatch.context() as patch:
        patch.chdir(workspace.root)
        run_stages(workspace, {"train": [["--family", "initial"]], "report": [[]]})
    assert digest(outputs) == before


def test_tune_with_zero_trials_writes_a_skip_record(tmp_path: Path) -> None:
    layout = synthetic_workspace(tmp_path / "ws", {**MODELING_OVERRIDES,
                                                  "tuning": {"n_trials": 0}})
    with pytest.MonkeyPatch.context() as patch:
        patch.chdir(layout.root)
        run_stages(layout, {"tune": [["--family", FAMILIES[0]]]})
    record = json.loads(layout.tuning(FAMILIES[0]).read_text())
    assert record["skipped"] is True and record["n_trials"] == 0


# --- findings and paper data ---------------------------------------------------------------


def test_compare_needs_both_headline_metrics_higher() -> None:
    reference = dict.fromkeys(METRIC_NAMES, 0.8)
    better_auc_only = {**reference, "roc_auc": 0.9, "balanced_accuracy": 0.79}
    verdict = findings.compare(better_auc_only, reference)
    assert not verdict["beats"] and verdict["n_metrics_higher"] == 1
    assert verdict["delta_roc_auc"] == pytest.approx(0.1)
    assert findings.compare({**reference, "roc_auc": 0.9, "balanced_accuracy": 0.81},
                            reference)["beats"]


def test_dominant_series_averages_over_families_and_methods() -> None:
    rows = [("a", "mdi", "Q3", 60.0), ("a", "mdi", "PSW_x", 40.0),
            ("a", "shap", "Q3", 20.0), ("a", "shap", "PSW_x", 80.0),
            ("b", "mdi", "Q3", 70.0), ("b", "mdi", "PSW_x", 30.0)]
    frame = pd.DataFrame(rows, columns=["family", "method", "series", "percent"])
    result = findings.dominant_series(frame)
    assert [e["series"] for e in result["overall"]] == ["Q3", "PSW_x"]
    assert result["overall"][0]["mean_percent"] == pytest.approx(50.0)
    assert result["leader_per_method"]["a"]["shap"]["series"] == "PSW_x"
    assert result["per_family"]["a"][0] == {"series": "PSW_x", "mean_percent": 60.0}
    assert result["top_two_match_paper"] and result["first_matches_paper"]


def test_the_labeller_line_dates_a_benchmark_by_its_fingerprint() -> None:
    old, new = "0123456789ab" + "c" * 52, "fedcba987654" + "d" * 52
    assert markdown.labeller_line("X", new, new) == "X was measured on the current labeller."
    assert markdown.labeller_line("X", old, new) == (
        "X was measured on an earlier labeller (fingerprint `0123456789ab`; the current one "
        "is `fedcba987654`).")
    assert markdown.labeller_line("X", None, new) == "X does not record which labeller it measured."
    assert "not known here" in markdown.labeller_line("X", old, None)


def test_paper_tables_as_printed() -> None:
    assert paper.TABLE2["statistical"]["roc_auc"] == 0.9526
    assert paper.TABLE2["initial"]["specificity"] == 0.6800
    assert paper.TABLE3["temporal"]["pca"]["roc_auc"] == 0.8707
    assert all(list(column) == list(METRIC_NAMES) for column in paper.TABLE2.values())
    assert paper.repeated_table3_arms() == ("mdi", "permutation", "extra_trees")
    assert (paper.PAPER_POOL_SIZE, paper.PAPER_STABLE_FRACTION) == (74_618, 0.444)


if __name__ == "__main__":
    sys.exit(pytest.main([__file__, "-q"]))


def test_dataset_and_solver_time_sections_set_the_dataset_beside_the_paper(
        workspace: PathTable) -> None:
    inputs = load_inputs(workspace, FAMILIES, "quick")
    coverage = {"S1_Q1": {"grid_values_covered": 0.5, "tv_distance": 0.1},
                "S1_Q2": {"grid_values_covered": 1.0, "tv_distance": 0.3},
                "S1_capture_ratio": {"grid_values_covered": None, "tv_distance": 0.2}}
    dataset = {
        "conditions": {"pool_size": 91_502, "grid": {"max_speed": 18.0},
                       "step_limits": {"min_step_time": 0.175},
                       "filters": {"capture_step_time": 0.15}},
        "labels": {"n_labelled": 800, "counts": {"stable": 300, "unstable": 480, "failed": 20},
                   "stable_fraction": 300 / 780, "stable_fraction_ci95": [0.35, 0.42],
                   "causes": {"step1": {"n": 400, "share_of_decided": 400 / 780,
                                        "share_ci95": [0.48, 0.55], "balanced": False},
                              "step2": {"n": 80, "share_of_decided": 80 / 780,
                                        "share_ci95": [0.08, 0.13], "balanced": True}}},
        "balance": {"n_per_class": 250, "n_per_class_requested": 250, "n_steps": 500,
                    "short_of_requested": False, "coverage": coverage},
        "solver_time": {"n": 780, "mean_s": 0.8, "total_s": 624.0, "q00_s": 0.2,
                        "q10_s": 0.3, "q50_s": 0.7, "q90_s": 1.4, "q100_s": 5.0},
    }
    audit = {"n": 200, "stable": 120, "unstable": 76, "false_unstable": 1,
             "false_unstable_rate": 1 / 76, "false_unstable_rate_ci95": [0.0003, 0.071],
             "false_stable": 0, "false_stable_rate": 0.0, "false_stable_rate_ci95": [0.0, 0.03]}
    text = markdown.dataset_section(replace(inputs, dataset=dataset, audit=audit))
    assert "| pool (conditions passing the filters) | 91,502 | 74,618 | 1.23× the paper's |" \
        in text
    assert "| stable fraction of the labelled (95% interval) | 38.5% [35.0%, 42.0%] | 44.4% |" \
        in text
    assert "| the robot's minimum step time (PSV bound on T₁, T₂) [s] | 0.175 |" in text
    assert "| the point mass's minimum step time (Δt_min of the 3-step filter) [s] | 0.150 |" \
        in text
    assert ("| unstable, cause `step1`: share of the decided (95% interval) | 51.3% [48.0%, "
            "55.0%] | not reported | 400 labels; not balanced (counted only) |") in text
    assert "| unstable, cause `step2`: share of the decided (95% interval) | 10.3%" in text
    assert "| grid joint-speed range [rad/s] | 18.0 |" in text
    assert ("| false-unstable rate of the labels (label audit, 95% interval) | 1.3% [0.0%, 7.1%]"
            " | not reported | 1 of 76 unstable labels of 200 uniform pool conditions |") in text
    assert "| false-stable rate of the labels (label audit, 95% interval) | 0.0%" in text
    assert ("The label audit (`reports/benchmarks/label_audit.json`) does not record which "
            "labeller it measured.") in text
    assert "false-step1" not in text  # an audit from before the causes has no such rate
    dated = markdown.dataset_section(replace(
        inputs, dataset=dataset, label_fingerprint="a" * 64,
        audit={**audit, "label_fingerprint": "a" * 64, "step1": 40, "false_step1": 1,
               "false_step1_rate": 1 / 40, "false_step1_rate_ci95": [0.0006, 0.13]}))
    assert "`reports/benchmarks/label_audit.json`) was measured on the current labeller." \
        in dated
    assert ("| false-step1 rate of the labels (label audit, 95% interval) | 2.5% [0.1%, 13.0%]"
            " | not reported | 1 of 40 step1 labels of 200 uniform pool conditions |") in dated
    assert "| balanced steps per class | 250 | 4,000 | 500 steps |" in text
    assert "| 75.0% |" in text and "0.300" in text and "Not available" not in text
    baseline = {"about": {"commit": "abc1234", "labels": "old labels", "sampling": "a band"},
                "labels": {"stable_fraction": 0.406},
                "findings": {"dominant_series": {"overall": [{"series": "CoM_y"},
                                                             {"series": "PSW_y"}]}},
                "metrics": {name: {"metrics": {"roc_auc": 0.9}} for name in inputs.names}}
    dominant = {"overall": [{"series": "Q3"}, {"series": "PSW_x"}]}
    changes = markdown.changes_section(replace(inputs, dataset=dataset, baseline=baseline),
                                       dominant)
    assert "| stable fraction of the labelled | 40.6% | 38.5% |  |" in changes
    auc = inputs.metrics(FAMILIES[0])["roc_auc"]
    assert f"| ROC AUC, {FAMILIES[0]} | 0.9000 | {auc:.4f} | {auc - 0.9:+.4f} |" in changes
    assert "| CoM_y, then PSW_y | Q3, then PSW_x |" in changes and "`abc1234`" in changes
    assert markdown.changes_section(inputs, dominant) == ""
    timing = markdown.solver_time_section(dataset["solver_time"], has_figure=True)
    assert "| q50 | 0.700 |" in timing and "figures/solver_time.png" in timing


@pytest.mark.slow
def test_dvc_repro_runs_the_modeling_stages_and_caches_them(tmp_path: Path) -> None:
    """``dvc repro`` of the modeling stages (the dataset and feature stages dropped from
    dvc.yaml, their outputs written synthetically) on one feature family: every stage runs
    and a second repro has nothing to do. (More families are more branches of the same
    stages: tests/test_serving.py adds one under DVC.)"""
    params = yaml.safe_load((REPO / "params.yaml").read_text())
    root = make_workspace(tmp_path / "repo", params)
    pipeline = yaml.safe_load((root / "dvc.yaml").read_text())
    mine = ("baseline", "train", *PER_FAMILY_STAGES, "report")
    pipeline["stages"] = {name: pipeline["stages"][name] for name in mine}
    # the champion comes from the register stage (tests/test_serving.py); its section of
    # the report then says it is not available
    pipeline["stages"]["report"]["deps"].remove("${reports}/serving/champion.json")
    pipeline["stages"]["report"]["deps"].remove("reports/benchmarks/label_audit.json")
    pipeline["stages"]["report"]["deps"].remove("${reports}/baseline")
    pipeline["stages"]["report"]["deps"].remove("${reports}/holdout")  # holdout_score, cv_groups
    # no library stage here: the report then calls today's labeller unknown
    pipeline["stages"]["report"]["deps"].remove("data/psv_library.parquet")
    (root / "dvc.yaml").write_text(yaml.safe_dump(pipeline, sort_keys=False))
    family = FAMILIES[0]
    layout = synthetic_workspace(root, {**MODELING_OVERRIDES, "features": {
        "families": {family: params["features"]["families"][family]}}})
    (layout.dataset_dir).mkdir(parents=True)
    write_json({"pool_size": 91_502, "grid": {"max_speed": 15.0},
                "step_limits": {"min_step_time": 0.15}}, layout.dataset_dir / "conditions.json")
    assert ran_stages(run_dvc(root, "repro")) == {"baseline", "report",
        *(f"{stage}@{family}" for stage in ("train", *PER_FAMILY_STAGES))}
    assert "| pool (conditions passing the filters) | 91,502 |" in layout.report.read_text()
    assert not ran_stages(run_dvc(root, "repro"))
    assert "roc_auc" in run_dvc(root, "metrics", "show", "--json").stdout


def test_the_report_and_the_domain_filter_agree_on_which_starts_are_outside_the_trunk_range(
        ) -> None:
    """The layers keep one rule in two places (report may not import psv): the report's
    trunk test equals the PSV domain's trunk row, edges of the closed range included."""
    from step_viability.dataset.grid import closure_q5
    from step_viability.psv.domain import domain_violation
    from step_viability.psv.params import PSVParams
    from step_viability.report.leakage import starts_outside_trunk_range
    from step_viability.robot.model import build_model
    from step_viability.robot.parameters import RABBIT

    trunk_range = (-0.7853982, 0.7853982)
    values = np.array([-1.57, -0.942, -0.7853982, -0.785398, 0.0, 0.7853982, 0.79])
    expected = [True, True, False, False, False, False, True]
    assert starts_outside_trunk_range(values, trunk_range).tolist() == expected
    postures = np.array([[0.0, 0.314, q3, 0.0, closure_q5(0.0, 0.314, 0.0, RABBIT.l)]
                         for q3 in values])
    verdict = domain_violation(build_model(), postures, PSVParams(trunk_range=trunk_range))
    assert (verdict == "trunk_angle").tolist() == expected
    assert set(verdict) <= {"", "trunk_angle"}
