"""Scoring off the grid (docs/holdout.md) on a small synthetic workspace: synthetic steps whose
label depends on their series, through the real stages featurize → train (the families and
the baseline) → importance → ablate → register, then a synthetic held-out table scored by
the holdout_score stage and the champion family's schemes by the cv_groups stage, in process.
The figures are checked against scikit-learn on predictions recomputed here, the leak check
on the states, and the report's section and findings on the stages' outputs."""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
from collections.abc import Iterator
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from mlflow import MlflowClient
from sklearn.metrics import roc_auc_score

from step_viability.config import load_params
from step_viability.dataset.grid import GridParams
from step_viability.dataset.schema import INITIAL_STATE_COLUMNS
from step_viability.modeling.bootstrap import balanced_resample
from step_viability.modeling.cross_validation import stable_probability
from step_viability.modeling.offgrid import HOLDOUT_ID, HeldOutSet, compare_scores
from step_viability.modeling.params import IMPORTANCE_METHODS
from step_viability.paths import PathTable
from step_viability.persistence import load_model
from step_viability.report import offgrid
from step_viability.serving.artifact import load_champion
from step_viability.serving.classifier import Answer
from step_viability.serving.falls import FALL_BOUNDS, Fall
from step_viability.serving.offgrid import (
    fall_summary,
    held_out_probability,
    refusal_summary,
    scored_rows,
    served_answers,
)
from step_viability.tracking.log import flatten
from step_viability.tracking.runs import RunRecord
from step_viability.tracking.store import tracking_uri
from test_pipeline_models import load_stage, run_stages, write_params
from test_serving import FAMILIES, OVERRIDES, SERIES, featurize, labelled_steps, write_steps

N_STEPS, N_HELD_OUT = 120, 60
STAGES = {
    "train": [["--family", family] for family in (*FAMILIES, "initial")],
    **{stage: [["--family", family] for family in FAMILIES]
       for stage in ("importance", "ablate", "tune")},
    "register": [[]],
}
CAUSES = ("step1", "step2", "capture_point", None)


def held_out_table(steps: list[dict[str, np.ndarray]], label: np.ndarray, seed: int,
                   causes: bool = True) -> pa.Table:
    """A held-out table as the holdout stage writes it: keyed by ``holdout_id``, one failed
    row (no label), S1 states far from every balanced step's, the series and, with
    ``causes``, a cause on every unstable row."""
    rng = np.random.default_rng(seed)
    n = len(steps)
    status = np.where(label == 1, "stable", "unstable").astype(object)
    status[3] = "failed"
    labels = pa.array([None if s == "failed" else int(v) for s, v in zip(status, label,
                                                                        strict=True)], pa.int8())
    columns: dict[str, Any] = {HOLDOUT_ID: np.arange(n, dtype=np.int64), "status": status,
                               "label": labels}
    if causes:
        columns["cause"] = pa.array([CAUSES[i % 3] if s == "unstable" else None
                                     for i, s in enumerate(status)], pa.string())
    columns |= {c: rng.uniform(5.0, 6.0, n) for c in INITIAL_STATE_COLUMNS}
    columns |= {s: pa.array([step[s] for step in steps], pa.list_(pa.float64())) for s in SERIES}
    return pa.table(columns)


def on_lattice(path: Path, grid: GridParams, seed: int) -> None:
    """The S1 states of the balanced steps at ``path`` set to distinct grid points (Q1..Q4 on
    k·angle_step, the speeds on −k·speed_step): what cv.groups and the neighbour share read."""
    rng = np.random.default_rng(seed)
    table = pq.read_table(path)
    indices = np.unique(np.column_stack([rng.integers(-3, 1, (4 * len(table), 4)),
                                         rng.integers(1, 5, (4 * len(table), 5))]), axis=0)
    indices = indices[rng.permutation(len(indices))[:len(table)]]
    values = np.column_stack([indices[:, :4] * grid.angle_step,
                              rng.normal(0.0, 0.1, len(table)),
                              -indices[:, 4:] * grid.speed_step])
    for j, column in enumerate(INITIAL_STATE_COLUMNS):
        table = table.set_column(table.column_names.index(column), column, pa.array(values[:, j]))
    pq.write_table(table, path)


def score(layout: PathTable) -> None:
    load_stage("holdout_score").main(["--root", str(layout.root),
                                      "--params", str(layout.root / "params.yaml")])


@pytest.fixture(scope="module")
def workspace(tmp_path_factory: pytest.TempPathFactory) -> Iterator[PathTable]:
    root = tmp_path_factory.mktemp("offgrid") / "ws"
    root.mkdir()
    (root / "dvc.yaml").write_text("stages: {}\n")
    write_params(root, {**OVERRIDES, "holdout": {"bootstrap": 300, "seed": 1},
                        "tuning": {"n_trials": 0}})
    layout = PathTable(root)
    steps, label = labelled_steps(N_STEPS, seed=1)
    write_steps(layout.steps, steps, label, planned=True)
    on_lattice(layout.steps, load_params(root / "params.yaml").dataset.grid, seed=6)
    held_steps, held_label = labelled_steps(N_HELD_OUT, seed=2)
    layout.holdout.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(held_out_table(held_steps, held_label, seed=3), layout.holdout)
    with pytest.MonkeyPatch.context() as patch:
        patch.chdir(root)
        for key in [k for k in os.environ if k.startswith(("MLFLOW_", "DVC_"))]:
            patch.delenv(key)
        featurize(root)
        run_stages(layout, {**STAGES, "holdout_score": [[]], "cv_groups": [[]], "report": [[]]})
        yield layout


@pytest.fixture(scope="module")
def scores(workspace: PathTable) -> dict[str, Any]:
    return json.loads(workspace.holdout_result("scores").read_text())


def champion_family(layout: PathTable) -> str:
    return load_champion(layout.champion_dir)[0].family


def test_every_model_is_scored_and_the_labels_are_counted(workspace: PathTable,
                                                          scores: dict[str, Any]) -> None:
    family = champion_family(workspace)
    assert set(scores["models"]) == {*FAMILIES, "initial", "champion", f"{family}/pca",
                                     *(f"{family}/top-{m}" for m in IMPORTANCE_METHODS)}
    table = pq.read_table(workspace.holdout).to_pandas()
    decided = table[table["status"] != "failed"]
    assert scores["n_labelled"] == N_HELD_OUT
    assert scores["counts"] == {"stable": int((decided["label"] == 1).sum()),
                                "unstable": int((decided["label"] == 0).sum()), "failed": 1}
    unstable = decided[decided["label"] == 0]["cause"]
    assert scores["unstable_causes"] == unstable.value_counts().sort_index().to_dict()
    assert scores["evaluated"]["n"] == len(decided) - scores["evaluated"][
        "excluded_undefined_features"] - scores["evaluated"]["excluded_visible_falls"]


def test_the_baseline_and_the_champion_scores_are_those_of_their_predictions(
        workspace: PathTable, scores: dict[str, Any]) -> None:
    """Recomputed here: the baseline's forest on the held-out S1 states, the champion's
    served answers (0 outside its domain); the ROC AUCs equal scikit-learn's, on the rows in
    holdout_id order with the failed row left out; every model's recall and specificity are
    at the champion's threshold, and the refusal share is the champion's."""
    assert scores["evaluated"]["n"] == N_HELD_OUT - 1  # every synthetic feature is defined
    held = HeldOutSet.read(workspace.holdout, SERIES)
    assert list(held.ids) == [i for i in range(N_HELD_OUT) if i != 3]
    initial = load_model(workspace.model("initial"))
    X = pd.DataFrame(held.states, columns=list(INITIAL_STATE_COLUMNS))
    p_initial = stable_probability(initial, X)
    baseline = scores["models"]["initial"]["holdout"]
    assert baseline["roc_auc"] == pytest.approx(roc_auc_score(held.y, p_initial), abs=1e-12)
    manifest, forest = load_champion(workspace.champion_dir)
    classifier = manifest.classifier(forest)
    t = classifier.threshold
    assert t != load_params(workspace.root / "params.yaml").modeling.metrics.threshold
    assert baseline["recall"] == pytest.approx(np.mean(p_initial[held.y == 1] > t))
    assert baseline["specificity"] == pytest.approx(np.mean(p_initial[held.y == 0] <= t))
    assert {r[part]["threshold"] for r in scores["models"].values()
            for part in ("oof", "holdout", "holdout_balanced")} == {classifier.threshold}
    answers = [classifier.answer_step(held.step(i)) for i in range(len(held))]
    p_champion = np.array([a.p_stable for a in answers])
    champion = scores["models"]["champion"]["holdout"]
    assert champion["roc_auc"] == pytest.approx(roc_auc_score(held.y, p_champion), abs=1e-12)
    assert champion["threshold"] == classifier.threshold
    predicted = p_champion > classifier.threshold
    assert champion["recall"] == pytest.approx(np.mean(predicted[held.y == 1]))
    assert champion["specificity"] == pytest.approx(np.mean(~predicted[held.y == 0]))
    refused = sum(not a.in_domain for a in answers)
    assert scores["refusals"]["n_refused"] == refused
    assert scores["refusals"]["share"] == pytest.approx(refused / len(held))


def test_every_figure_has_its_interval_and_the_oof_one_is_the_train_stage_s(
        workspace: PathTable, scores: dict[str, Any]) -> None:
    for name, record in scores["models"].items():
        for part in ("oof", "holdout", "holdout_balanced"):
            for metric in ("roc_auc", "balanced_accuracy", "specificity", "recall"):
                low, high = record[part][f"{metric}_ci95"]
                assert low <= high, (name, part, metric)
        assert record["delta_roc_auc"] == pytest.approx(
            record["holdout"]["roc_auc"] - record["oof"]["roc_auc"])
        balanced = record["holdout_balanced"]
        assert balanced["n_stable"] == balanced["n_unstable"] == min(
            record["holdout"]["n_stable"], record["holdout"]["n_unstable"])
    for family in (*FAMILIES, "initial"):
        trained = json.loads(workspace.metrics(family).read_text())["metrics"]
        assert scores["models"][family]["oof"]["roc_auc"] == pytest.approx(
            trained["roc_auc"], abs=1e-12)
    metrics = json.loads(workspace.holdout_result("metrics").read_text())["holdout"]
    assert metrics["models"]["champion"]["roc_auc"] == scores["models"]["champion"][
        "holdout"]["roc_auc"]
    assert metrics["refusal_share"] == scores["refusals"]["share"]


def test_the_scores_are_logged_to_mlflow_as_holdout(workspace: PathTable,
                                                   scores: dict[str, Any]) -> None:
    """The stage's MLflow run holds every headline figure as ``holdout.*``, equal to
    reports/holdout/metrics.json, and scores.json as an artifact."""
    record = RunRecord.read(workspace.run_record("holdout_score"))
    client = MlflowClient(tracking_uri(workspace.root))
    logged = client.get_run(record.run_id).data.metrics
    metrics = json.loads(workspace.holdout_result("metrics").read_text())
    assert {k: v for k, v in logged.items() if k.startswith("holdout.")} == pytest.approx(
        flatten(metrics))
    champion = scores["models"]["champion"]
    assert logged["holdout.models.champion.roc_auc"] == pytest.approx(
        champion["holdout"]["roc_auc"])
    assert logged["holdout.models.champion.oof_roc_auc"] == pytest.approx(
        champion["oof"]["roc_auc"])
    assert logged["holdout.models.champion.roc_auc_ci95_low"] == pytest.approx(
        champion["holdout"]["roc_auc_ci95"][0])
    assert "scores.json" in {a.path for a in client.list_artifacts(record.run_id)}


def test_the_latency_benchmark_times_held_out_and_grid_steps(workspace: PathTable,
                                                             tmp_path: Path) -> None:
    spec = importlib.util.spec_from_file_location(
        "holdout_latency", Path(__file__).resolve().parents[1] / "benchmarks" /
        "holdout_latency.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    result = module.measure(workspace.root, workspace.root / "params.yaml", calls=40, rounds=2,
                            seed=0)
    assert result["holdout"]["n_distinct_steps"] == N_HELD_OUT - 1
    assert result["grid"]["n_distinct_steps"] == N_STEPS
    for name in ("holdout", "grid"):
        assert result[name]["calls"] == 40
        assert 0 < result[name]["p50_ms"] <= result[name]["p99_ms"]
    assert result["holdout_over_grid"]["p99"] == pytest.approx(
        result["holdout"]["p99_ms"] / result["grid"]["p99_ms"])


def test_a_rerun_gives_identical_bytes(workspace: PathTable) -> None:
    paths = [workspace.holdout_result(n) for n in ("scores", "metrics", "cv_groups")]
    before = [p.read_bytes() for p in paths]
    score(workspace)
    load_stage("cv_groups").main(["--root", str(workspace.root),
                                  "--params", str(workspace.root / "params.yaml")])
    assert [p.read_bytes() for p in paths] == before


@pytest.mark.parametrize("table", ["labels", "steps", "library"])
def test_a_held_out_state_in_a_training_table_stops_the_scoring(
        workspace: PathTable, tmp_path: Path, capsys: pytest.CaptureFixture[str],
        table: str) -> None:
    """A held-out state placed in a training table (the balanced steps, the labels, the
    warm-start library) under a grid id, off by 1e-12 in every coordinate: the stage finds
    it on the states and stops, naming the table."""
    copy = PathTable(tmp_path / "ws")
    shutil.copytree(workspace.root, copy.root)
    steps = pq.read_table(copy.steps).to_pandas()
    held = HeldOutSet.read(copy.holdout, SERIES)
    for j, column in enumerate(INITIAL_STATE_COLUMNS):
        steps.loc[5, column] = held.states[7, j] + 1e-12
    path = {"labels": copy.labels, "steps": copy.steps, "library": copy.plan_library}[table]
    columns = list(steps.columns) if table == "steps" else ["condition_id",
                                                            *INITIAL_STATE_COLUMNS]
    pq.write_table(pa.Table.from_pandas(steps[columns], preserve_index=False), path)
    with pytest.raises(SystemExit) as stopped:
        score(copy)
    assert stopped.value.code == 2
    assert f"'{table}': 1" in capsys.readouterr().err


def test_a_held_out_set_of_one_class_is_scored_out_of_fold_only(workspace: PathTable,
                                                                 tmp_path: Path) -> None:
    """A handful of stable held-out states (the tiny profile's case): every model keeps its
    out-of-fold figures and has no held-out ones, the DVC metrics only the out-of-fold, and
    the report says so in its table and its figure."""
    copy = PathTable(tmp_path / "ws")
    shutil.copytree(workspace.root, copy.root)
    steps, label = labelled_steps(40, seed=2)
    stable = [step for step, y in zip(steps, label, strict=True) if y == 1][:6]
    pq.write_table(held_out_table(stable, np.ones(6, int), seed=3), copy.holdout)
    score(copy)
    scores = json.loads(copy.holdout_result("scores").read_text())
    assert scores["counts"] == {"stable": 5, "unstable": 0, "failed": 1}
    for record in scores["models"].values():
        assert record["holdout"] is None and record["delta_roc_auc"] is None
        assert record["oof"]["roc_auc"] is not None
    metrics = json.loads(copy.holdout_result("metrics").read_text())["holdout"]
    assert set(metrics["models"]["champion"]) == {"oof_roc_auc", "oof_balanced_accuracy"}
    text = offgrid.offgrid_section(scores, None)
    assert "| **champion** |" in text and "| — |" in text
    offgrid.offgrid_figure(scores).savefig(tmp_path / offgrid.FIGURE)
    assert held_out_probability(load_model(copy.model("initial")),
                                pd.DataFrame(columns=list(INITIAL_STATE_COLUMNS))).size == 0


def test_a_table_keyed_by_condition_id_is_not_a_held_out_set(tmp_path: Path) -> None:
    steps, label = labelled_steps(6, seed=4)
    table = held_out_table(steps, label, seed=5)
    path = tmp_path / "holdout.parquet"
    pq.write_table(table.rename_columns(["condition_id", *table.column_names[1:]]), path)
    with pytest.raises(ValueError, match="holdout_id"):
        HeldOutSet.read(path, SERIES)


def test_held_out_labels_without_causes_are_read(tmp_path: Path) -> None:
    steps, label = labelled_steps(6, seed=4)
    path = tmp_path / "holdout.parquet"
    pq.write_table(held_out_table(steps, label, seed=5, causes=False), path)
    held = HeldOutSet.read(path, SERIES)
    assert held.causes is None and len(held) == 5


def test_one_class_held_out_has_no_held_out_figures() -> None:
    oof = pd.DataFrame({"y_true": [0, 1, 0, 1, 1, 0], "p_stable": [.1, .9, .4, .6, .8, .3]})
    record = compare_scores(oof, np.ones(4, int), np.array([.2, .6, .7, .9]), 0.5, 200, 0)
    assert record["oof"]["roc_auc"] == 1.0
    assert record["holdout"] is None and record["delta_roc_auc"] is None


def test_the_scoring_of_known_scores() -> None:
    """Out of fold, scores that separate the classes (ROC AUC 1); held out, scores that rank
    every stable row above every unstable one but the stable .3, which is below two: ROC AUC
    1 − 2/(n₁ n₀) = 15/16, Δ = −1/16; at t = 0.5 recall 7/8, specificity 1, balanced accuracy
    15/16; the class-balanced resample keeps every unstable row and four stable ones, and its
    figures are those of its rows."""
    oof = pd.DataFrame({"y_true": [1, 1, 1, 0, 0, 0], "p_stable": [.9, .8, .7, .3, .2, .1]})
    y = np.array([1] * 8 + [0] * 4)
    p = np.array([.9, .8, .85, .7, .95, .6, .65, .3, .1, .2, .4, .35])
    record = compare_scores(oof, y, p, 0.5, 500, 0)
    assert record["oof"]["roc_auc"] == 1.0 and record["oof"]["balanced_accuracy"] == 1.0
    held = record["holdout"]
    assert held["roc_auc"] == pytest.approx(15 / 16)
    assert held["recall"] == pytest.approx(7 / 8) and held["specificity"] == 1.0
    assert held["balanced_accuracy"] == pytest.approx(15 / 16)
    assert record["delta_roc_auc"] == pytest.approx(-1 / 16)
    assert (held["n"], held["n_stable"], held["n_unstable"], held["threshold"]) == (12, 8, 4, .5)
    low, high = held["roc_auc_ci95"]
    assert low < 15 / 16 <= high <= 1.0
    rows = balanced_resample(y, 0)
    assert set(np.flatnonzero(y == 0)) <= set(rows) and len(rows) == 8
    balanced = record["holdout_balanced"]
    assert (balanced["n_stable"], balanced["n_unstable"]) == (4, 4)
    stable = p[rows][y[rows] == 1]
    assert balanced["recall"] == pytest.approx(np.mean(stable > .5))
    assert balanced["roc_auc"] == pytest.approx(roc_auc_score(y[rows], p[rows]))


def test_refusals_and_visible_falls_are_counted_apart() -> None:
    answers = pd.DataFrame({
        "p_stable": [.9, 0., .2, 0., .7], "stable": [True, False, False, False, True],
        "in_domain": [True, False, True, True, True],
        "domain_bound": ["", "CoM_y max", "", "", ""],
        "visible_fall": ["", "", "", "Q3 above psv.trunk_range", ""],
        "undefined": [False] * 5})
    refusals = refusal_summary(answers)
    assert (refusals["n"], refusals["n_refused"]) == (4, 1)
    assert refusals["share"] == 0.25 and refusals["bounds"] == {"CoM_y max": 1}
    held = HeldOutSet(np.arange(5), np.array([1, 0, 0, 0, 1]),
                      [None, "step2", "step1", "step1", None], np.zeros((5, 10)), {})
    falls = fall_summary(answers, held, rule_served=True)
    assert falls["n"] == 1 and falls["rule_accuracy"] == 1.0
    assert falls["unstable_causes"] == {"step1": 1}


def test_steps_the_served_rule_answers_are_set_apart_through_the_hook() -> None:
    """A classifier whose answers carry a visible fall (``Answer.fall``, as the served rule
    gives them): those steps are neither refused nor scored, and the rule's accuracy is the
    share of them labelled unstable."""
    steps = [{"i": np.array([float(i)])} for i in range(6)]
    fall = Fall(0, -1.7)

    def answer_step(step: dict[str, np.ndarray]) -> Answer:
        falls = step["i"][0] < 3
        return Answer(0.0 if falls else 0.8, not falls, (), fall if falls else None)

    classifier = SimpleNamespace(domain=SimpleNamespace(bound_names=lambda: ("CoM_y max",)),
                                 answer_step=answer_step)
    answers = served_answers(classifier, steps)
    names = (FALL_BOUNDS[0], "")
    assert answers["visible_fall"].tolist() == [names[0]] * 3 + [""] * 3
    assert refusal_summary(answers)["n"] == 3
    held = HeldOutSet(np.arange(6), np.array([0, 0, 1, 1, 1, 0]), None, np.zeros((6, 10)),
                      {"i": [s["i"] for s in steps]})
    falls = fall_summary(answers, held, rule_served=True)
    assert (falls["n"], falls["n_unstable"], falls["per_bound"]) == (3, 2, {names[0]: 3})
    assert falls["rule_accuracy"] == pytest.approx(2 / 3) and falls["unstable_causes"] is None
    X = pd.DataFrame({"x": np.arange(6.0)})
    rows = scored_rows(held, answers, {"m": X}, {"m": SimpleNamespace(X=X)})
    assert rows.tolist() == [3, 4, 5]


def test_served_answers_of_the_champion(workspace: PathTable) -> None:
    """Every row is the classifier's own answer, its visible fall included."""
    manifest, forest = load_champion(workspace.champion_dir)
    classifier = manifest.classifier(forest)
    steps = labelled_steps(5, seed=9)[0]
    answers = served_answers(classifier, steps)
    expected = [classifier.answer_step(s) for s in steps]
    assert answers["p_stable"].tolist() == [a.p_stable for a in expected]
    assert answers["in_domain"].tolist() == [a.in_domain for a in expected]
    assert answers["visible_fall"].tolist() == [a.visible_fall for a in expected]


def test_cv_groups_random_scheme_is_the_train_stage_s_and_groups_stay_whole(
        workspace: PathTable) -> None:
    record = json.loads(workspace.holdout_result("cv_groups").read_text())
    family = champion_family(workspace)
    assert record["family"] == family and set(record["schemes"]) == {"none", "posture", "block"}
    trained = json.loads(workspace.metrics(family).read_text())["metrics"]
    assert record["schemes"]["none"]["models"][family]["roc_auc"] == pytest.approx(
        trained["roc_auc"], abs=1e-12)
    for scheme, result in record["schemes"].items():
        share = result["leak"]["share_with_neighbour_in_training"]
        assert 0.0 <= share <= result["leak"]["share_with_neighbour"] <= 1.0, scheme
        assert sum(result["fold_sizes"]) == N_STEPS
    assert record["schemes"]["none"]["n_groups"] == N_STEPS


def test_the_report_section_and_findings(workspace: PathTable, scores: dict[str, Any],
                                         tmp_path: Path) -> None:
    cv = json.loads(workspace.holdout_result("cv_groups").read_text())
    text = offgrid.offgrid_section(scores, cv)
    assert text.startswith("## Off the grid")
    for name in scores["models"]:
        assert f"| {name} |" in text or f"| **{name}** |" in text
    champion = scores["models"]["champion"]["holdout"]
    low, high = champion["roc_auc_ci95"]
    assert f"{champion['roc_auc']:.4f} [{low:.4f}, {high:.4f}]" in text
    assert "Grouped against random cross-validation" in text and "`posture`" in text
    share = cv["schemes"]["block"]["leak"]["share_with_neighbour_in_training"]
    assert f"{100 * share:.1f}%" in text
    found = offgrid.offgrid_findings(scores, cv)
    assert found["counts"] == scores["counts"]
    assert found["unstable_causes"] == scores["unstable_causes"]
    assert set(found["models"]) == set(scores["models"])
    assert set(found["cv_groups"]["schemes"]) == {"none", "posture", "block"}
    figure = offgrid.offgrid_figure(scores)
    figure.savefig(tmp_path / offgrid.FIGURE)
    assert (tmp_path / offgrid.FIGURE).stat().st_size > 0
    assert "Not available" in offgrid.offgrid_section(None, None)


def test_the_report_stage_writes_the_section_the_figure_and_the_findings(
        workspace: PathTable, scores: dict[str, Any]) -> None:
    cv = json.loads(workspace.holdout_result("cv_groups").read_text())
    report = workspace.report.read_text()
    assert offgrid.offgrid_section(scores, cv) in report
    assert (workspace.figures_dir / offgrid.FIGURE).stat().st_size > 0
    found = json.loads(workspace.findings.read_text())["holdout"]
    assert found == json.loads(json.dumps(offgrid.offgrid_findings(scores, cv)))
    assert found["n_labelled"] == N_HELD_OUT and found["counts"]["failed"] == 1
