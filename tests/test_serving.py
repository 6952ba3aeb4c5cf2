"""The champion: selection, operating point, the flat forest against scikit-learn, the
served model's input validation, the registry, and `mlflow models serve` over HTTP.

The workspace is built from synthetic steps (``features.synthetic``) whose label depends
on their raw series, through the real stages featurize → train → importance → ablate →
register, in process; held-out steps are drawn the same way and never seen by the stages.
"""

from __future__ import annotations

import dataclasses
import http.client
import json
import os
import re
import shutil
import socket
import subprocess
import sys
import textwrap
import time
import urllib.parse
import warnings
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import mlflow
import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
import yaml
from mlflow import MlflowClient
from sklearn.ensemble import RandomForestClassifier
from sklearn.metrics import roc_auc_score

from conftest import VENV_BIN, make_workspace, merge, ran_stages, run_dvc, stage_environment
from step_viability.config import ParamsError, parse_params
from step_viability.dataset.schema import INITIAL_STATE_COLUMNS
from step_viability.features.synthetic import synthetic_step
from step_viability.modeling.params import IMPORTANCE_METHODS, METRIC_NAMES
from step_viability.modeling.results import load_ablation
from step_viability.paths import PathTable
from step_viability.persistence import canonical_skops, load_model, save_model
from step_viability.report.stick import PLANNED_STEP_CHANNELS
from step_viability.robot.parameters import RABBIT
from step_viability.serving.artifact import load_champion, load_classifier
from step_viability.serving.c_export.harness import agreement, compile_harness, harness_answers
from step_viability.serving.champion import fall_rule, raw_steps
from step_viability.serving.classifier import StepClassifier, StepInputError, validated_steps
from step_viability.serving.domain import Envelope, max_com_height
from step_viability.serving.falls import FALL_BOUNDS
from step_viability.serving.forest import flatten_forest, predict_stable
from step_viability.serving.params import ChampionParams
from step_viability.serving.registry import (
    load_served_model,
    model_uri,
    profile_alias,
    python_path_kept,
    register_version,
)
from step_viability.serving.selection import (
    ALL_FEATURES,
    Candidate,
    operating_point,
    select_champion,
)
from step_viability.tracking.runs import RunRecord
from test_pipeline_models import load_stage, run_stages, write_params

REPO = Path(__file__).resolve().parents[1]
SERIES = ("Q3", "CoM_y", "PSW_x", "PSW_y")
N_STEPS, N_HELD_OUT = 120, 150
OVERRIDES: dict[str, Any] = {
    "model": {"n_estimators": 30},
    "cv": {"n_splits": 3},
    "importance": {"permutation_repeats": 2, "shap_sample_size": 30, "top_k": 5},
    "ablation": {"k": 3},
    "champion": {"latency_calls": 300, "latency_batch": 32, "min_samples": 100,
                 "max_samples": 1000, "envelope_margin": 0.05},
}
FAMILIES = ("statistical", "temporal", "advanced")
MODELING_STAGES = {
    **{stage: [["--family", family] for family in FAMILIES]
       for stage in ("train", "importance", "ablate")},
    "register": [[]], "export": [[]],
}


def labelled_steps(n: int, seed: int) -> tuple[list[dict[str, np.ndarray]], np.ndarray]:
    """Synthetic steps (their CoM lowered by 0.2 m: the synthetic 0.5 m is above this robot's
    reach, serving.domain) and a label read off their series: stable when the swing foot
    lifts little for its forward travel and the CoM stays high (with 10% of the labels
    flipped)."""
    rng = np.random.default_rng(seed)
    steps = [synthetic_step(int(rng.integers(120, 320)), rng) for _ in range(n)]
    for step in steps:
        step["CoM_y"] -= 0.2
    score = np.array([s["PSW_y"].max() / (np.ptp(s["PSW_x"]) + 0.05) - 2.0 * s["CoM_y"].min()
                      for s in steps])
    label = (score < np.median(score)).astype(np.int8)
    flip = rng.random(n) < 0.1
    return steps, np.where(flip, 1 - label, label).astype(np.int8)


def write_steps(path: Path, steps: list[dict[str, np.ndarray]], label: np.ndarray,
                planned: bool = False) -> None:
    """The balanced-step table of ``steps``; with ``planned``, also the initial state and the
    other planned-step channels the baseline and the report read (seeded noise and ramps)."""
    columns: dict[str, Any] = {s: [step[s] for step in steps] for s in SERIES}
    extra: dict[str, Any] = {}
    if planned:
        rng = np.random.default_rng(5)
        extra = {c: rng.normal(0.0, 0.3, len(steps)) for c in INITIAL_STATE_COLUMNS}
        extra["margin"] = np.where(label == 1, -1.0, 1.0) * rng.uniform(0.001, 0.05, len(steps))
        columns |= {c: [np.linspace(-0.2, 0.2, step["Q3"].size) for step in steps]
                    for c in PLANNED_STEP_CHANNELS if c not in SERIES}
    table = pa.table({"condition_id": np.arange(len(steps), dtype=np.int64) * 7 + 3,
                      "status": np.where(label == 1, "stable", "unstable"),
                      "label": label, **extra,
                      **{c: pa.array(v, pa.list_(pa.float64())) for c, v in columns.items()}})
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path)


# The first stable balanced step crosses the trunk range's upper end and the CoM floor by
# these much [rad, m], once each, as a certified plan crosses between its nodes: the served
# rule's tolerances (the other balanced steps stay well inside).
CROSSING_Q3, CROSSING_COM = 0.005, 3e-4


def balanced_steps() -> tuple[list[dict[str, np.ndarray]], np.ndarray]:
    """The balanced set: :func:`labelled_steps` with the first stable step crossing the PSV
    bounds by ``CROSSING_Q3`` and ``CROSSING_COM``."""
    steps, label = labelled_steps(N_STEPS, seed=1)
    psv = yaml.safe_load((REPO / "params.yaml").read_text())["psv"]
    crossing = steps[int(np.flatnonzero(label == 1)[0])]
    crossing["Q3"][50] = psv["trunk_range"][1] + CROSSING_Q3
    crossing["CoM_y"][90] = psv["min_com_height"] - CROSSING_COM
    return steps, label


def featurize(root: Path) -> None:
    stage = load_stage("featurize")
    for family in ("statistical", "temporal", "advanced"):
        stage.main(["--family", family, "--params", str(root / "params.yaml"),
                    "--root", str(root)])


@pytest.fixture(scope="module")
def workspace(tmp_path_factory: pytest.TempPathFactory) -> Iterator[PathTable]:
    root = tmp_path_factory.mktemp("serving") / "ws"
    root.mkdir()
    (root / "dvc.yaml").write_text("stages: {}\n")
    write_params(root, OVERRIDES)
    steps, label = balanced_steps()
    layout = PathTable(root)
    write_steps(layout.steps, steps, label)
    with pytest.MonkeyPatch.context() as patch:
        patch.chdir(root)
        for key in [k for k in os.environ if k.startswith(("MLFLOW_", "DVC_"))]:
            patch.delenv(key)
        featurize(root)
        run_stages(layout, MODELING_STAGES)
        mlflow.set_tracking_uri(f"sqlite:///{root / 'mlflow.db'}")
        yield layout


@pytest.fixture(scope="module")
def held_out() -> tuple[list[dict[str, np.ndarray]], np.ndarray]:
    return labelled_steps(N_HELD_OUT, seed=2)


def champion_record(layout: PathTable) -> dict[str, Any]:
    return json.loads((layout.root / "reports" / "serving" / "champion.json").read_text())


# --- selection and operating point ---------------------------------------------------------


def test_champion_is_the_best_top_k_candidate_with_the_fewest_sensors(workspace: PathTable) -> None:
    record = champion_record(workspace)
    rows = record["candidates"]
    # the scores, recomputed from the out-of-fold predictions the stages wrote
    ablation = load_ablation(workspace, FAMILIES).oof
    for row in rows:
        oof = (pd.read_csv(workspace.oof(row["family"])) if row["method"] == ALL_FEATURES
               else ablation[(ablation["family"] == row["family"])
                             & (ablation["arm"] == row["method"])])
        assert row["roc_auc"] == pytest.approx(roc_auc_score(oof["y_true"], oof["p_stable"]),
                                               abs=1e-12)
    top_k = [r for r in rows if r["method"] != ALL_FEATURES]
    best = max(r["roc_auc"] for r in top_k)
    champion = next(r for r in rows if r["champion"])
    assert champion["candidate"] == record["champion"]
    assert champion["roc_auc"] == best and champion["method"] != ALL_FEATURES
    assert len(champion["sensors"]) == min(len(r["sensors"]) for r in top_k
                                           if r["roc_auc"] == best)
    assert len(rows) == 3 * (1 + 4)  # per family: the full forest and four top-k
    manifest, _ = load_champion(workspace.root / "models" / "champion")
    assert len(manifest.columns) == 3 and manifest.candidate == record["champion"]


def test_threshold_is_the_lowest_meeting_the_target_specificity(workspace: PathTable) -> None:
    point = champion_record(workspace)["operating_point"]
    manifest, _ = load_champion(workspace.root / "models" / "champion")
    family, method = manifest.family, manifest.method
    oof = pd.read_csv(workspace.ablation_oof(family))
    oof = oof[oof["arm"] == method]
    unstable = oof.loc[oof["y_true"] == 0, "p_stable"].to_numpy()
    assert np.mean(unstable <= point["threshold"]) >= 0.95 == point["target_specificity"]
    lower = [t for t in np.unique(np.r_[0.0, oof["p_stable"]]) if t < point["threshold"]]
    assert all(np.mean(unstable <= t) < 0.95 for t in lower)
    assert manifest.threshold == point["threshold"]


def candidate(family: str, method: str, features: tuple[str, ...], scores: list[float],
              y: list[int]) -> Candidate:
    return Candidate(family, method, features, pd.DataFrame({"y_true": y, "p_stable": scores}))


def test_rules_ties_and_budget() -> None:
    y = [0, 0, 1, 1]
    perfect, good = [0.1, 0.2, 0.8, 0.9], [0.1, 0.6, 0.5, 0.9]
    full = candidate("a", ALL_FEATURES, ("Q3__x", "CoM_y__x", "PSW_x__x"), perfect, y)
    three = candidate("a", "mdi", ("Q3__x", "CoM_y__x", "PSW_x__x"), perfect, y)
    two = candidate("a", "shap", ("Q3__x", "Q3__y", "PSW_x__x"), perfect, y)
    weak = candidate("b", "mdi", ("Q3__x",), good, y)
    pool = [full, three, two, weak]
    assert select_champion(pool, ChampionParams()).champion is two  # tie → fewer sensors
    # the full forest ties too, but has more sensors; alone on top it wins best_overall
    better_full = candidate("a", ALL_FEATURES, ("Q3__x",), perfect, y)
    assert select_champion([better_full, three], ChampionParams(rule="best_overall")
                           ).champion is better_full
    assert select_champion([better_full, three], ChampionParams()).champion is three
    budget = ChampionParams(rule="latency_budget", latency_budget_ms=0.2)
    p99 = {full.name: 0.1, three.name: 0.3, two.name: 0.25, weak.name: 0.05}
    assert select_champion(pool, budget, p99).champion is full
    with pytest.raises(ValueError, match="latency_budget_ms"):
        select_champion(pool, ChampionParams(rule="latency_budget", latency_budget_ms=0.01),
                        p99)
    # within roc_auc_tie of the best, the single-sensor weak model wins
    assert select_champion(pool, ChampionParams(roc_auc_tie=0.3)).champion is weak


def test_operating_point_brute_force() -> None:
    rng = np.random.default_rng(3)
    y = rng.integers(0, 2, 200)
    p = np.round(np.clip(0.3 * y + rng.normal(0.35, 0.2, 200), 0, 1), 2)
    for target in (0.5, 0.8, 0.95, 1.0):
        point = operating_point(y, p, target)
        spec = [np.mean(p[y == 0] <= t) for t in np.unique(np.r_[0.0, p])]
        expected = np.unique(np.r_[0.0, p])[np.argmax(np.array(spec) >= target)]
        assert point["threshold"] == expected
        assert point["specificity"] >= target
        assert point["n_false_stable"] == int(np.sum(p[y == 0] > expected))


# --- fast path -------------------------------------------------------------------------------


def test_flat_forest_equals_sklearn_on_every_held_out_row(workspace: PathTable,
                                                          held_out: Any) -> None:
    manifest, forest = load_champion(workspace.root / "models" / "champion")
    classifier = manifest.classifier(forest)
    steps = classifier.validated(held_out[0])
    X = np.stack([classifier.features(step) for step in steps])
    expected = forest.predict_proba(X)[:, 1]
    assert np.max(np.abs(classifier.predict_proba(steps) - expected)) <= 1e-9
    assert 0.0 < expected.mean() < 1.0


@pytest.mark.parametrize("weighted", [False, True])
def test_flat_forest_compares_in_float32_like_sklearn(weighted: bool) -> None:
    """Inputs on and around the float64 thresholds: a forest compared in float64 takes the
    other branch for some of them; impure, weighted leaves check the leaf fractions."""
    rng = np.random.default_rng(4)
    X = rng.normal(size=(300, 4))
    y = (X[:, 0] + 0.5 * X[:, 1] + rng.normal(0, 0.7, 300) > 0).astype(int)
    forest = RandomForestClassifier(
        n_estimators=25, max_depth=4, random_state=0,
        class_weight="balanced" if weighted else None).fit(X, y)
    thresholds = np.concatenate([t.tree_.threshold[t.tree_.feature >= 0]
                                 for t in forest.estimators_])
    features = np.concatenate([t.tree_.feature[t.tree_.feature >= 0]
                               for t in forest.estimators_])
    probe = np.tile(np.median(X, axis=0), (3 * thresholds.size, 1))
    for k, offset in enumerate((0.0, 1e-9, -1e-9)):
        rows = np.arange(thresholds.size) + k * thresholds.size
        probe[rows, features] = thresholds + offset
    flat = flatten_forest(forest)
    assert np.max(np.abs(predict_stable(flat, probe) - forest.predict_proba(probe)[:, 1])) == 0
    float64_path = _predict_float64(flat, probe)
    assert np.any(float64_path != forest.predict_proba(probe)[:, 1])


def _predict_float64(flat: Any, X: np.ndarray) -> np.ndarray:
    """The same walk without the float32 cast: the mistake the test above must catch."""
    out = np.zeros(len(X))
    for row, x in enumerate(X):
        for root in flat.roots:
            node = root
            while flat.feature[node] >= 0:
                node = (flat.left[node] if x[flat.feature[node]] <= flat.threshold[node]
                        else flat.right[node])
            out[row] += flat.value[node]
    return out / flat.n_trees


def test_skops_files_are_byte_reproducible(tmp_path: Path) -> None:
    rng = np.random.default_rng(5)
    X, y = rng.normal(size=(80, 3)), rng.integers(0, 2, 80)
    paths = []
    for i in range(2):
        forest = RandomForestClassifier(n_estimators=5, random_state=1).fit(X, y)
        paths.append(tmp_path / f"forest{i}.skops")
        save_model(forest, paths[-1])
    assert paths[0].read_bytes() == paths[1].read_bytes()
    assert np.array_equal(load_model(paths[0]).predict_proba(X), forest.predict_proba(X))
    assert canonical_skops(paths[0].read_bytes()) == paths[0].read_bytes()


def test_c_export_gives_the_labels_of_python_on_every_held_out_step(
        workspace: PathTable, held_out: Any, tmp_path: Path) -> None:
    """The sources the export stage wrote, compiled again with gcc here: the labels,
    probabilities and domain decisions of Python on every held-out step and on the
    physically impossible steps of ``IMPOSSIBLE``."""
    executable = exported_harness(workspace, tmp_path)
    manifest, forest = load_champion(workspace.root / "models" / "champion")
    classifier = manifest.classifier(forest)
    steps = classifier.validated(held_out[0] + list(impossible_steps(held_out).values()))
    expected = classifier.answer(steps)
    c = harness_answers(executable, steps)
    assert np.array_equal(c.label, [a.stable for a in expected])
    assert np.max(np.abs(c.p_stable - [a.p_stable for a in expected])) <= 1e-6
    assert np.array_equal(c.in_domain, [a.in_domain for a in expected])
    assert np.array_equal(c.bound, [a.first_bound for a in expected])
    compared = agreement(c, expected)
    assert compared["labels_equal"] and compared["domain_equal"]
    assert compared["n_out_of_domain"] == sum(not a.in_domain for a in expected) > 0
    assert c.in_domain[-len(IMPOSSIBLE):].tolist() == [0] * len(IMPOSSIBLE)
    check = json.loads((workspace.root / "reports" / "serving" / "embedded.json").read_text())
    assert check["labels_equal"] and check["n_steps"] == N_STEPS and check["c_us_per_step"] > 0
    assert check["domain_equal"] and check["n_out_of_domain"] == 0
    assert "generated" in (tmp_path / "step_viability.c").read_text()[:400].lower()


def exported_harness(workspace: PathTable, directory: Path) -> Path:
    """The sources of the export stage compiled in ``directory``."""
    for path in (workspace.root / "models" / "embedded").iterdir():
        shutil.copy(path, directory)
    return compile_harness(directory)


# --- the domain ------------------------------------------------------------------------------

# The reported reproductions (HTTP 200 "stable" before the domain) and a CoM one double above
# the robot's reach: name → the reason the answer must give.
IMPOSSIBLE = {
    "all four series constant at 1.0": "CoM_y max 1 m above the robot's reach (0.3899 m)",
    "CoM_y 5 m": "CoM_y max 5 m above the robot's reach (0.3899 m)",
    "CoM_y just above the reach": "CoM_y max 0.3899 m above the robot's reach (0.3899 m)",
}


def impossible_steps(held_out: Any) -> dict[str, dict[str, np.ndarray]]:
    """The steps of :data:`IMPOSSIBLE`, made from the first held-out step."""
    step = held_out[0][0]
    n = step["Q3"].size
    top = step["CoM_y"].copy()
    top[n // 2] = np.nextafter(max_com_height(RABBIT), 1.0)
    return dict(zip(IMPOSSIBLE, [{s: np.ones(n) for s in SERIES},
                                 {**step, "CoM_y": np.full(n, 5.0)},
                                 {**step, "CoM_y": top}], strict=True))


def test_training_and_held_out_steps_are_in_the_domain(workspace: PathTable,
                                                       held_out: Any) -> None:
    """The register stage wrote the envelope of the balanced steps' features (as the served
    classifier computes them) and the robot's bounds: every training step is in the domain,
    and so is every held-out step (which the comparisons of this module rely on)."""
    classifier = load_classifier(workspace.champion_dir)
    training = classifier.validated(raw_steps(workspace.steps, SERIES))
    X = np.array([classifier.features(step) for step in training])
    envelope = classifier.domain.envelope
    assert envelope.minimum == tuple(X.min(axis=0)) and envelope.maximum == tuple(X.max(axis=0))
    assert envelope.margin == OVERRIDES["champion"]["envelope_margin"]
    assert [b.series for b in classifier.domain.bounds] == ["Q3", "CoM_y"]
    assert classifier.domain.bounds[1].high == max_com_height(RABBIT)
    assert all(a.in_domain for a in classifier.answer(training))
    assert all(a.in_domain for a in classifier.answer(classifier.validated(held_out[0])))


def test_impossible_steps_are_answered_out_of_the_domain_in_process(
        workspace: PathTable, held_out: Any) -> None:
    """Through the classifier and the registered pyfunc: in_domain false, stable false,
    p_stable 0 and the reason; a genuine step beside them is answered as before."""
    classifier = load_classifier(workspace.champion_dir)
    steps = impossible_steps(held_out)
    for name, step in steps.items():
        answer = classifier.answer_step(step)
        assert (answer.in_domain, answer.stable, answer.p_stable) == (False, False, 0.0), name
        assert IMPOSSIBLE[name] in answer.domain, (name, answer.domain)
    model = load_served_model("models:/step-viability@champion")
    genuine = held_out[0][1]
    served = model.predict(pd.DataFrame([*steps.values(), genuine]))
    assert list(served.columns) == ["p_stable", "stable", "in_domain", "domain", "visible_fall"]
    assert served["in_domain"].tolist() == [False] * len(IMPOSSIBLE) + [True]
    assert not served["stable"][:-1].any() and (served["p_stable"][:-1] == 0).all()
    for reason, domain in zip(IMPOSSIBLE.values(), served["domain"], strict=False):
        assert reason in domain
    expected = classifier.answer_step(genuine)
    assert served.iloc[-1].tolist() == [expected.p_stable, expected.stable, True, "", ""]
    assert served["p_stable"].dtype == np.float64 and served["stable"].dtype == np.bool_


def narrowed(classifier: StepClassifier, step: np.ndarray, column: int) -> StepClassifier:
    """``classifier`` with an envelope that holds every feature of ``step`` but ``column``,
    just above its maximum."""
    features = [float(v) for v in classifier.features(step)]
    maximum = features.copy()
    maximum[column] = features[column] - 1e-9 * (1 + abs(features[column]))
    minimum = [min(f, m) for f, m in zip(features, maximum, strict=True)]
    envelope = Envelope(classifier.columns, tuple(minimum), tuple(maximum), 0.0)
    return dataclasses.replace(classifier, domain=dataclasses.replace(classifier.domain,
                                                                      envelope=envelope))


def test_a_feature_outside_the_training_envelope_names_its_column(workspace: PathTable,
                                                                  held_out: Any) -> None:
    """A genuine step whose last feature lies just above the envelope: not in the domain,
    the column named, through the classifier and through the pyfunc's output table."""
    classifier = load_classifier(workspace.champion_dir)
    step = classifier.validated(held_out[0][:1])[0]
    column = len(classifier.columns) - 1
    tight = narrowed(classifier, step, column)
    (answer,) = tight.answer([step])
    assert not answer.in_domain and not answer.stable and answer.p_stable == 0.0
    assert answer.domain.startswith(f"{classifier.columns[column]} ")
    assert "above the training envelope" in answer.domain
    assert tight.domain.bound_names()[answer.violations[0].bound].startswith(
        f"{classifier.columns[column]} <= ")
    model = load_served_model("models:/step-viability@champion")
    model.unwrap_python_model().classifier = tight
    served = model.predict(pd.DataFrame(held_out[0][:1]))
    assert served.iloc[0].tolist() == [0.0, False, False, answer.domain, ""]


@pytest.mark.parametrize("kind", ["guarded", "plain"])
def test_impossible_steps_are_answered_out_of_the_domain_over_http(
        servers: dict[str, str], kind: str, held_out: Any) -> None:
    """Through ``mlflow models serve`` (and the guarded launcher): HTTP 200, in_domain and
    stable false, p_stable 0, the reason (no visible fall: the physical bounds come first,
    though the constant step's Q3 of 1 rad is beyond the trunk range); the genuine step beside
    them in the domain; a visibly falling step stable false, p_stable 0, the bound named."""
    steps = impossible_steps(held_out)
    falling = falling_steps(held_out)["Q3 above by more"][0]
    body = {"dataframe_records": as_json([*steps.values(), held_out[0][1], falling])}
    status, text = request(f"{servers[kind]}/invocations", json.dumps(body).encode())
    assert status == 200, text
    predictions = json.loads(text)["predictions"]
    for reason, answer in zip(IMPOSSIBLE.values(), predictions, strict=False):
        assert answer["in_domain"] is False and answer["stable"] is False, answer
        assert answer["p_stable"] == 0.0 and reason in answer["domain"], answer
        assert answer["visible_fall"] == "", answer
    assert predictions[-2]["in_domain"] is True and predictions[-2]["domain"] == ""
    assert predictions[-2]["visible_fall"] == ""
    assert predictions[-1] == {"p_stable": 0.0, "stable": False, "in_domain": True,
                               "domain": "", "visible_fall": "Q3 above psv.trunk_range"}


def test_impossible_steps_are_answered_out_of_the_domain_in_c(
        workspace: PathTable, held_out: Any, tmp_path: Path) -> None:
    """Through the exported C: in_domain 0, label 0, p_stable 0 and the bound Python names."""
    classifier = load_classifier(workspace.champion_dir)
    steps = classifier.validated(list(impossible_steps(held_out).values()))
    c = harness_answers(exported_harness(workspace, tmp_path), steps)
    assert c.in_domain.tolist() == c.label.tolist() == c.p_stable.tolist() == [0] * len(steps)
    names = classifier.domain.bound_names()
    assert [names[b] for b in c.bound] == [f"CoM_y <= {max_com_height(RABBIT)!r}"] * len(steps)
    assert c.value.tolist() == [1.0, 5.0, float(np.nextafter(max_com_height(RABBIT), 1.0))]


# --- visible falls ---------------------------------------------------------------------------


def falling_steps(held_out: Any) -> dict[str, tuple[dict[str, np.ndarray], str]]:
    """The first held-out step with one sample of Q3 or CoM_y moved beyond a PSV bound by a
    little more or less than the rule's tolerance: name → (step, the bound it visibly crosses,
    "" for none)."""
    psv = yaml.safe_load((REPO / "params.yaml").read_text())["psv"]
    (lo, hi), h_min = psv["trunk_range"], psv["min_com_height"]
    base = held_out[0][0]

    def edited(series: str, value: float) -> dict[str, np.ndarray]:
        step = {k: v.copy() for k, v in base.items()}
        step[series][60] = value
        return step

    return {"Q3 above by more": (edited("Q3", hi + CROSSING_Q3 + 1e-4), FALL_BOUNDS[1]),
            "Q3 above by less": (edited("Q3", hi + CROSSING_Q3 - 1e-4), ""),
            "Q3 below by more": (edited("Q3", lo - CROSSING_Q3 - 1e-4), FALL_BOUNDS[0]),
            "CoM_y below by more": (edited("CoM_y", h_min - CROSSING_COM - 1e-5), FALL_BOUNDS[2]),
            "CoM_y below by less": (edited("CoM_y", h_min - CROSSING_COM + 1e-5), "")}


def test_the_registered_rule_holds_the_largest_excess_of_the_stable_balanced_steps(
        workspace: PathTable) -> None:
    """The register stage stored psv.trunk_range and psv.min_com_height with the largest
    excess of the stable balanced steps (here CROSSING_Q3 and CROSSING_COM, of one step) as
    tolerances, in the artifact, the champion record and the run's metrics; no balanced step
    is answered as falling, though one stable step crosses both bounds."""
    params = parse_params(yaml.safe_load((workspace.root / "params.yaml").read_text()))
    manifest, forest = load_champion(workspace.champion_dir)
    rule = manifest.fall_rule
    assert rule == fall_rule(workspace.steps, params.psv.trunk_range, params.psv.min_com_height)
    assert rule.trunk_range == params.psv.trunk_range
    assert rule.min_com_height == params.psv.min_com_height
    assert rule.tolerance == pytest.approx(CROSSING_Q3, abs=1e-9)
    assert rule.com_height_tolerance == pytest.approx(CROSSING_COM, abs=1e-9)
    assert champion_record(workspace)["fall_rule"] == rule.to_json()
    run = MlflowClient().get_run(RunRecord.read(workspace.run_record("register")).run_id)
    assert run.data.metrics["fall_rule.tolerance_q3_rad"] == rule.tolerance
    assert run.data.metrics["fall_rule.tolerance_com_y_m"] == rule.com_height_tolerance
    classifier = manifest.classifier(forest)
    training = classifier.validated(raw_steps(workspace.steps, SERIES))
    assert [a.fall for a in classifier.answer(training)] == [None] * len(training)


def test_visible_falls_are_answered_unstable_in_every_path(workspace: PathTable, held_out: Any,
                                                          tmp_path: Path) -> None:
    """A step crossing a bound by more than the tolerance: stable false, p_stable 0, in the
    domain, the bound named, through the in-process classifier, the registered pyfunc and the
    exported C; by less than the tolerance it is the forest's, as before."""
    cases = falling_steps(held_out)
    steps = [step for step, _ in cases.values()]
    names = [name for _, name in cases.values()]
    classifier = load_classifier(workspace.champion_dir)
    answers = [classifier.answer_step(step) for step in steps]
    assert [a.visible_fall for a in answers] == names
    for answer, name in zip(answers, names, strict=True):
        if name:
            assert (answer.stable, answer.p_stable, answer.in_domain, answer.domain) == (
                False, 0.0, True, "")

    model = load_served_model("models:/step-viability@champion")
    served = model.predict(pd.DataFrame(steps))
    assert served["visible_fall"].tolist() == names
    assert served.values.tolist() == [[a.p_stable, a.stable, a.in_domain, a.domain,
                                       a.visible_fall] for a in answers]

    c = harness_answers(exported_harness(workspace, tmp_path), classifier.validated(steps))
    assert [FALL_BOUNDS[k] if k >= 0 else "" for k in c.fall] == names
    fell = c.fall >= 0
    assert c.label[fell].tolist() == c.p_stable[fell].tolist() == [0] * 3
    assert c.in_domain[fell].tolist() == [1] * 3
    assert agreement(c, answers)["falls_equal"] and agreement(c, answers)["labels_equal"]


# --- input validation ------------------------------------------------------------------------


def good_step(n: int = 200) -> dict[str, np.ndarray]:
    return synthetic_step(n, np.random.default_rng(6))


BAD_REQUESTS: dict[str, tuple[Any, str]] = {
    "missing series": ({k: v for k, v in good_step().items() if k != "Q3"}, "missing series"),
    "extra series": ({**good_step(), "Q4": good_step()["Q3"]}, "unexpected series ['Q4']"),
    "NaN sample": ({**good_step(), "CoM_y": np.r_[np.nan, good_step()["CoM_y"][1:]]},
                   "sample 0 is nan"),
    "infinite sample": ({**good_step(), "PSW_x": np.r_[good_step()["PSW_x"][:-1], np.inf]},
                        "sample 199 is inf"),
    "too short": (good_step(50), "50 samples; at least 100"),
    "too long": (good_step(1200), "1200 samples; at most 1000"),
    "beyond a double": ({**good_step(), "Q3": [10**400] * 200}, "beyond the range of a double"),
    "ragged": ({**good_step(), "PSW_y": good_step()["PSW_y"][:150]}, "different lengths"),
    "text": ({**good_step(), "Q3": "0.1, 0.2"}, "got str"),
    "text samples": ({**good_step(), "Q3": ["a"] * 200}, "expected numbers"),
    "booleans": ({**good_step(), "Q3": [True] * 200}, "expected numbers"),
    "null": ({**good_step(), "Q3": None}, "no samples"),
    "nested": ({**good_step(), "Q3": np.ones((200, 2))}, "flat array"),
    "scalar": ({**good_step(), "Q3": 0.3}, "got float"),
}


@pytest.mark.parametrize("case", sorted(BAD_REQUESTS))
def test_bad_steps_are_rejected_naming_the_problem(case: str) -> None:
    row, message = BAD_REQUESTS[case]
    with pytest.raises(StepInputError, match=None) as error:
        validated_steps([row], SERIES, 100, 1000)
    assert message in str(error.value)


def test_empty_batch_and_valid_steps() -> None:
    with pytest.raises(StepInputError, match="empty batch"):
        validated_steps([], SERIES, 100, 1000)
    step = {**good_step(), "PSW_x": list(range(200))}  # integers are numbers
    (array,) = validated_steps([step], SERIES, 100, 1000)
    assert array.shape == (4, 200) and array.dtype == np.float64
    assert np.array_equal(array[2], np.arange(200.0))


def test_champion_params_are_validated_naming_the_parameter() -> None:
    params = yaml.safe_load((REPO / "params.yaml").read_text())
    for key, value, expected in (("rule", "fastest", "champion.rule"),
                                 ("target_specificity", 1.5, "champion.target_specificity"),
                                 ("alias", "latest", "champion.alias"),
                                 ("colour", "red", "champion.colour"),
                                 ("min_samples", 226, "champion.min_samples"),
                                 ("max_samples", 450, "champion.max_samples"),
                                 ("fall_rule", "often", "champion.fall_rule"),
                                 ("fall_rule", 1, "champion.fall_rule")):
        bad = {**params, "champion": {**params["champion"], key: value}}
        with pytest.raises(ParamsError, match=expected.replace(".", r"\.")):
            parse_params(bad)


def test_register_stops_before_work_when_steps_are_shorter_than_min_samples(
        tmp_path: Path) -> None:
    root = tmp_path / "ws"
    root.mkdir()
    (root / "dvc.yaml").write_text("stages: {}\n")
    write_params(root, {**OVERRIDES, "champion": {"min_samples": 130}})
    steps, label = labelled_steps(20, seed=3)  # 120 to 320 samples
    write_steps(PathTable(root).steps, steps, label)
    with pytest.raises(SystemExit) as stopped:
        load_stage("register").main(["--root", str(root), "--params", str(root / "params.yaml")])
    assert stopped.value.code == 2
    assert not (root / "mlflow.db").exists() and not (root / "models").exists()


# --- registry --------------------------------------------------------------------------------


def test_registry_alias_loads_and_predicts_like_the_classifier(workspace: PathTable,
                                                               held_out: Any) -> None:
    client = MlflowClient()
    version = client.get_model_version_by_alias("step-viability", "champion")
    for key in ("latency.p50_ms", "latency.p95_ms", "latency.p99_ms",
                "latency.batch_steps_per_s", "latency.forest_skops_bytes", "threshold",
                "selection_rule", "dataset_sha256", "params_sha256", "git_commit",
                "artifact_digest"):
        assert version.tags[key], key
    assert float(version.tags["latency.p99_ms"]) > 0
    assert "p99" in version.description and version.tags["selection_rule"] == "best_top_k"
    frame = pd.DataFrame([{s: step[s].tolist() for s in SERIES} for step in held_out[0][:40]])
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        path_before = list(sys.path)
        model = load_served_model("models:/step-viability@champion")
        served = model.predict(frame)
    # MLflow put the model's code directory (a part of the package) first on sys.path, and
    # the loader took it off again: Dask workers spawned later in this process import the
    # whole package
    assert sys.path == path_before
    # predict's DataFrame hint: MLflow neither asks for hints nor infers an input schema
    assert not [w for w in caught if "type hint" in str(w.message)], caught
    assert model.metadata.get_input_schema() is None
    manifest, forest = load_champion(workspace.root / "models" / "champion")
    expected = manifest.classifier(forest).predict_proba(
        manifest.classifier(forest).validated(held_out[0][:40]))
    assert np.array_equal(served["p_stable"].to_numpy(), expected)
    assert np.array_equal(served["stable"].to_numpy(), expected > manifest.threshold)
    with pytest.raises(mlflow.exceptions.MlflowException, match="unexpected series"):
        model.predict(frame.assign(extra=frame["Q3"]))
    # the threshold param (signature) replaces the operating point, validated
    assert np.array_equal(model.predict(frame, params={"threshold": 0.0})["stable"], expected > 0)
    for bad in (float("nan"), -0.1, 2):
        with pytest.raises(mlflow.exceptions.MlflowException, match="threshold"):
            model.predict(frame, params={"threshold": bad})


def test_served_model_loads_without_the_solver_and_modeling_stack(workspace: PathTable,
                                                                  tmp_path: Path) -> None:
    """In a fresh process where casadi, dask, optuna and shap cannot be imported, the
    registered model loads from the code it carries and predicts."""
    script = tmp_path / "load.py"
    script.write_text(textwrap.dedent(f"""
        import sys
        class Blocked:
            def find_spec(self, name, path=None, target=None):
                if name.split(".")[0] in {{"casadi", "dask", "distributed", "optuna", "shap"}}:
                    raise ImportError("blocked: " + name)
        sys.meta_path.insert(0, Blocked())
        import json, mlflow, pandas as pd
        mlflow.set_tracking_uri("sqlite:///{workspace.root / 'mlflow.db'}")
        model = mlflow.pyfunc.load_model("models:/step-viability@champion")
        import step_viability
        body = json.load(open("{workspace.serving_dir / 'example_request.json'}"))
        p = model.predict(pd.DataFrame(body["dataframe_records"]))["p_stable"][0]
        print(json.dumps({{"p": float(p), "package": step_viability.__file__}}))
    """))
    result = subprocess.run([sys.executable, str(script)], capture_output=True, text=True,
                            env=stage_environment(), cwd=tmp_path)
    assert result.returncode == 0, result.stderr[-3000:]
    answer = json.loads(result.stdout.strip().splitlines()[-1])
    assert "mlartifacts" in answer["package"] and "/code/step_viability/" in answer["package"]
    body = json.loads((workspace.serving_dir / "example_request.json").read_text())
    manifest, forest = load_champion(workspace.champion_dir)
    assert answer["p"] == manifest.classifier(forest).predict_step(body["dataframe_records"][0])


def test_rerunning_register_does_not_add_a_version(workspace: PathTable) -> None:
    client = MlflowClient()
    artifact = workspace.root / "models" / "champion"
    before = {p.name: p.read_bytes() for p in artifact.iterdir()}
    n_versions = len(client.search_model_versions("name = 'step-viability'"))
    with pytest.MonkeyPatch.context() as patch:
        patch.chdir(workspace.root)
        run_stages(workspace, {"register": [[]]})
    assert len(client.search_model_versions("name = 'step-viability'")) == n_versions == 1
    assert {p.name: p.read_bytes() for p in artifact.iterdir()} == before
    registry = json.loads((workspace.root / "reports" / "serving" / "registry.json").read_text())
    assert registry["new_version"] is False and registry["version"] == 1


def test_an_experiment_registers_a_version_but_leaves_the_alias(workspace: PathTable) -> None:
    """An experiment (``DVC_EXP_NAME`` set) with another forest size registers the new
    artifact as a version tagged with the experiment, and ``@champion`` stays; only the
    explicit promotion moves it. The committed params then restore the champion."""
    from step_viability.serving import promote

    client = MlflowClient()
    champion = client.get_model_version_by_alias("step-viability", "champion")
    champion_tags = dict(champion.tags)
    params = workspace.root / "params.yaml"
    committed = params.read_text()
    artifact = workspace.root / "models" / "champion"
    before = {p.name: p.read_bytes() for p in artifact.iterdir()}
    trees = parse_params(yaml.safe_load(committed)).modeling.model.n_estimators
    with pytest.MonkeyPatch.context() as patch:
        patch.chdir(workspace.root)
        patch.setenv("DVC_EXP_NAME", "bigger-forest")
        write_params(workspace.root, merge(OVERRIDES, {"model": {"n_estimators": trees + 5}}))
        try:
            run_stages(workspace, {"register": [[]]})
        finally:
            params.write_text(committed)
    new = max(client.search_model_versions("name = 'step-viability'"),
              key=lambda v: int(v.version))
    assert int(new.version) > int(champion.version)
    assert new.tags["dvc_exp_name"] == "bigger-forest"
    assert "model.n_estimators" in new.tags["params_changed"].split(",")
    still = client.get_model_version_by_alias("step-viability", "champion")
    assert still.version == champion.version and dict(still.tags) == champion_tags
    registry = json.loads((workspace.serving_dir / "registry.json").read_text())
    assert registry["alias"] is None
    assert registry["model_uri"] == f"models:/step-viability/{new.version}"
    # the explicit promotion moves the alias; a bad version is an error naming it
    promote.main([str(new.version), "--params", str(params), "--root", str(workspace.root)])
    assert client.get_model_version_by_alias("step-viability", "champion").version == new.version
    with pytest.raises(SystemExit) as stopped:
        promote.main(["999", "--params", str(params), "--root", str(workspace.root)])
    assert stopped.value.code == 2
    # the workspace pipeline on the committed params moves it back to its artifact
    with pytest.MonkeyPatch.context() as patch:
        patch.chdir(workspace.root)
        run_stages(workspace, {"register": [[]]})
    assert client.get_model_version_by_alias("step-viability", "champion").version \
        == champion.version
    assert {p.name: p.read_bytes() for p in artifact.iterdir()} == before


def test_a_paper_run_registers_its_own_version_and_alias_and_leaves_the_quick_one(
        workspace: PathTable) -> None:
    """The register stage on ``profile: paper`` (its results under ``reports/paper``) adds a
    version tagged ``profile=paper`` behind ``@champion-paper``, even for an artifact equal
    to the quick champion's, and ``@champion`` stays; promoting a paper version moves
    ``@champion-paper``, never ``@champion``."""
    from step_viability.serving import promote

    client = MlflowClient()
    champion = client.get_model_version_by_alias("step-viability", "champion")
    assert champion.tags["profile"] == "quick"
    paper_layout = PathTable(workspace.root, Path("reports/paper"))
    for name in ("oof", "ablation", "importance", "metrics", "plots"):
        shutil.copytree(workspace.reports_dir / name, paper_layout.reports_dir / name)
    params = workspace.root / "params.yaml"
    committed = params.read_text()
    paper_params = yaml.safe_load(committed) | {"profile": "paper", "reports": "reports/paper"}
    try:
        params.write_text(yaml.safe_dump(paper_params, sort_keys=False))
        with pytest.MonkeyPatch.context() as patch:
            patch.chdir(workspace.root)
            run_stages(workspace, {"register": [[]]})
        paper = client.get_model_version_by_alias("step-viability", "champion-paper")
        assert paper.tags["profile"] == "paper" and paper.version != champion.version
        assert paper.tags["artifact_digest"] == champion.tags["artifact_digest"]
        registry = json.loads((paper_layout.serving_dir / "registry.json").read_text())
        assert (registry["alias"], registry["version"]) == ("champion-paper", int(paper.version))
        still = client.get_model_version_by_alias("step-viability", "champion")
        assert still.version == champion.version and still.tags["profile"] == "quick"
        promote.main([str(paper.version), "--params", str(params), "--root",
                      str(workspace.root)])
        assert client.get_model_version_by_alias("step-viability", "champion").version \
            == champion.version
    finally:
        params.write_text(committed)
        shutil.rmtree(paper_layout.reports_dir)


def test_params_changed_since_commit_names_the_edited_keys(tmp_path: Path) -> None:
    from step_viability.tracking.git import params_changed_since_commit

    git = ["git", "-c", "user.name=t", "-c", "user.email=t@t", "-C", str(tmp_path)]
    (tmp_path / "params.yaml").write_text("model:\n  n_estimators: 10\n  max_depth: 4\n"
                                          "cv: {n_splits: 5}\n")
    subprocess.run(["git", "init", "-q", str(tmp_path)], check=True)
    subprocess.run([*git, "add", "params.yaml"], check=True)
    subprocess.run([*git, "commit", "-qm", "params"], check=True)
    assert params_changed_since_commit(tmp_path) == []
    (tmp_path / "params.yaml").write_text("model:\n  n_estimators: 12\n  max_depth: 4\n"
                                          "cv: {n_splits: 5}\ntuning: {n_trials: 3}\n")
    assert params_changed_since_commit(tmp_path) == ["model.n_estimators", "tuning.n_trials"]


class RecordingClient:
    """The registry calls of :func:`record_registration`, recorded instead of made."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, ...]] = []

    def set_model_version_tag(self, name: str, version: str, key: str, value: str) -> None:
        self.calls.append(("tag", key, value))

    def update_model_version(self, name: str, version: str, description: str) -> None:
        self.calls.append(("describe", description))

    def set_registered_model_alias(self, name: str, alias: str, version: str) -> None:
        self.calls.append(("alias", alias, version))

    def get_model_version(self, name: str, version: str) -> Any:
        return dataclasses.replace(VERSION, version=version)


@dataclasses.dataclass(frozen=True)
class FakeVersion:
    name: str
    version: str


VERSION = FakeVersion("step-viability", "3")


@pytest.mark.parametrize(("experiment", "new", "moved", "tagged"), [
    (None, False, "champion", {"profile"}),
    (None, True, "champion", {"profile"}),
    ("exp-1", True, None, {"profile", "dvc_exp_name", "params_changed"}),
    ("exp-1", False, None, set()),
])
def test_the_alias_moves_outside_experiments_only(tmp_path: Path, experiment: str | None,
                                                  new: bool, moved: str | None,
                                                  tagged: set[str]) -> None:
    from step_viability.serving.registry import record_registration

    (tmp_path / "params.yaml").write_text("model: {n_estimators: 10}\n")  # no git: all changed
    client = RecordingClient()
    version, alias = record_registration(
        client, VERSION, new=new, alias="champion", experiment=experiment,
        tags={"profile": "quick"}, workspace=tmp_path,
        description=lambda tags: f"{len(tags)} tags")
    assert (version, alias) == (VERSION, moved)
    assert {call[1] for call in client.calls if call[0] == "tag"} == tagged
    assert [call for call in client.calls if call[0] == "alias"] == (
        [("alias", "champion", "3")] if moved else [])
    if tagged:
        assert ("describe", f"{len(tagged)} tags") in client.calls
    if experiment and new:
        assert ("tag", "dvc_exp_name", "exp-1") in client.calls
        assert ("tag", "params_changed", "model.n_estimators") in client.calls


# --- HTTP ------------------------------------------------------------------------------------


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def request(url: str, body: bytes | None = None,
            content_type: str | None = "application/json") -> tuple[int, str]:
    """POST ``body`` (GET without one) with exactly this Content-Type (None: no header)."""
    parts = urllib.parse.urlsplit(url)
    connection = http.client.HTTPConnection(parts.hostname, parts.port, timeout=60)
    try:
        headers = {"Content-Type": content_type} if body is not None and content_type else {}
        connection.request("GET" if body is None else "POST", parts.path, body, headers)
        response = connection.getresponse()
        return response.status, response.read().decode()
    finally:
        connection.close()


# The guarded server's limits, lowered so that the tests send a few MB, not 30.
MAX_BODY_BYTES, MAX_ERROR_BYTES = 4_000_000, 2000


@pytest.fixture(scope="module")
def servers(workspace: PathTable) -> Iterator[dict[str, str]]:
    """The champion alias served on free loopback ports, both started at once: ``guarded``
    by the documented launcher (``serving.serve``, body limit and error cap lowered) and
    ``plain`` by ``mlflow models serve``."""
    uri = "models:/step-viability@champion"
    commands = {
        "guarded": [str(VENV_BIN / "python"), "-m", "step_viability.serving.serve", "-m", uri,
                    "-h", "127.0.0.1", "--max-body-bytes", str(MAX_BODY_BYTES),
                    "--max-error-bytes", str(MAX_ERROR_BYTES)],
        "plain": [str(VENV_BIN / "mlflow"), "models", "serve", "-m", uri, "--env-manager",
                  "local", "-h", "127.0.0.1"],
    }
    environment = stage_environment(MLFLOW_TRACKING_URI=f"sqlite:///{workspace.root}/mlflow.db")
    started: dict[str, tuple[subprocess.Popen[bytes], str, Path]] = {}
    try:
        for kind, command in commands.items():
            port, log_path = free_port(), workspace.root / f"serve-{kind}.log"
            with open(log_path, "w") as log:
                process = subprocess.Popen(
                    [*command, "-p", str(port)], cwd=workspace.root, env=environment,
                    stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
            started[kind] = (process, f"http://127.0.0.1:{port}", log_path)
        deadline = time.monotonic() + 180
        for process, base, log_path in started.values():
            while time.monotonic() < deadline:
                assert process.poll() is None, log_path.read_text()
                try:
                    if request(f"{base}/health")[0] == 200:
                        break
                except OSError:
                    pass
                time.sleep(0.5)
            else:
                pytest.fail(f"{base} did not answer /health within 180 s")
        yield {kind: base for kind, (_, base, _) in started.items()}
    finally:
        for process, _, _ in started.values():
            os.killpg(process.pid, 15)
            process.wait(timeout=30)


@pytest.fixture(scope="module")
def server(servers: dict[str, str]) -> str:
    """The documented way to serve: the guarded launcher."""
    return servers["guarded"]


def as_json(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [{k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in r.items()}
            for r in rows]


@pytest.mark.parametrize("kind", ["guarded", "plain"])
def test_served_champion_answers_like_in_process(workspace: PathTable, servers: dict[str, str],
                                                 kind: str, held_out: Any) -> None:
    steps = held_out[0][:5]
    manifest, forest = load_champion(workspace.root / "models" / "champion")
    classifier = manifest.classifier(forest)
    expected = classifier.predict_proba(classifier.validated(steps))
    records = as_json(steps)
    for body in ({"dataframe_records": records},
                 {"dataframe_split": {"columns": list(SERIES),
                                      "data": [[r[s] for s in SERIES] for r in records]}},
                 {"inputs": records}):
        status, text = request(f"{servers[kind]}/invocations", json.dumps(body).encode())
        assert status == 200, text
        predictions = json.loads(text)["predictions"]
        assert [p["p_stable"] for p in predictions] == pytest.approx(expected, abs=1e-12)
        assert [p["stable"] for p in predictions] == list(expected > manifest.threshold)


@pytest.mark.parametrize("kind", ["guarded", "plain"])
def test_the_threshold_param_is_honoured_or_rejected(servers: dict[str, str], kind: str,
                                                     held_out: Any) -> None:
    """``params.threshold`` replaces the operating point for one request (a finite number in
    [0, 1]); anything else is a 400 naming the param, through either server."""
    records = json.dumps({"dataframe_records": as_json(held_out[0][:5])})
    url = f"{servers[kind]}/invocations"
    answers = {}
    for threshold in ("0.0", "1", "null"):
        status, text = request(url, f'{records[:-1]}, "params": {{"threshold": {threshold}}}}}'
                               .encode())
        assert status == 200, (threshold, text)
        answers[threshold] = json.loads(text)["predictions"]
    assert [p["stable"] for p in answers["0.0"]] == [p["p_stable"] > 0 for p in answers["0.0"]]
    assert not any(p["stable"] for p in answers["1"])
    for threshold in ("-1", "1e400", "1.5", '"0.5"', "true", "[0.5]"):
        status, text = request(url, f'{records[:-1]}, "params": {{"threshold": {threshold}}}}}'
                               .encode())
        assert status == 400 and "threshold" in text, (threshold, status, text)


def malformed_requests() -> dict[str, tuple[bytes, str, str]]:
    """name → (body, content type, a phrase the error message must hold)."""
    step = as_json([good_step()])[0]
    records = {name: ({"dataframe_records": as_json([row])}, phrase)
               for name, (row, phrase) in BAD_REQUESTS.items()}
    requests = {name: (json.dumps(body).encode(), "application/json", phrase)
                for name, (body, phrase) in records.items()}
    requests |= {
        "empty batch": (json.dumps({"dataframe_records": []}).encode(), "application/json",
                        "empty batch"),
        "empty split": (json.dumps({"dataframe_split": {"columns": list(SERIES), "data": []}})
                        .encode(), "application/json", "empty batch"),
        "empty arrays": (json.dumps({"dataframe_records": [dict.fromkeys(SERIES, [])]}).encode(),
                         "application/json", "0 samples"),
        "second step missing a series": (
            json.dumps({"dataframe_records": [step, {"Q3": step["Q3"]}]}).encode(),
            "application/json", "step 1"),
        "repeated column": (
            json.dumps({"dataframe_split": {"columns": [*SERIES, "Q3"],
                                            "data": [[step[s] for s in (*SERIES, "Q3")]]}})
            .encode(), "application/json", "more than once"),
        "not JSON": (b"{steps: [", "application/json", "JSON"),
        "unknown envelope": (json.dumps({"steps": [step]}).encode(), "application/json",
                             "input fields"),
        "bare list": (json.dumps([step]).encode(), "application/json", "Received a list"),
        "CSV": (b"Q3,CoM_y,PSW_x,PSW_y\n1,2,3,4\n", "text/csv",
                "series 'Q3': expected an array of numbers, got int"),
        "plain text": (b"hello", "text/plain", "content type"),
    }
    return requests


@pytest.mark.parametrize("kind", ["guarded", "plain"])
def test_malformed_requests_get_4xx_with_a_message(servers: dict[str, str], kind: str) -> None:
    server = servers[kind]
    cases = malformed_requests()
    assert len(cases) >= 20
    answers = {name: request(f"{server}/invocations", body, content_type)
               for name, (body, content_type, _) in cases.items()}
    server_errors = {n: a for n, a in answers.items() if a[0] >= 500}
    assert not server_errors
    for name, (status, text) in answers.items():
        assert 400 <= status < 500, (name, status, text)
        assert cases[name][2].lower() in text.lower(), (name, text)
    assert request(f"{server}/health")[0] == 200
    status, text = request(f"{server}/invocations",
                           json.dumps({"dataframe_records": as_json([good_step()])}).encode())
    assert status == 200, text


def test_the_guard_answers_what_mlflow_would_answer_with_500_or_an_echo(
        server: str, workspace: PathTable) -> None:
    """Through the documented launcher: no Content-Type is JSON; deep nesting is a 400; an
    oversized body a 413; a big body that is not JSON, or a step quoting a long text, a 400
    no longer than the cap that still holds the model's message; undeclared params a 400."""
    url = f"{server}/invocations"
    good = (workspace.serving_dir / "example_request.json").read_bytes()
    status, text = request(url, good, content_type=None)
    assert status == 200 and "p_stable" in text, text
    assert request(url, b"Q3 = [1, 2]", content_type=None)[0] == 400
    for depth in (40, 5000):  # MLflow's parser gives up (500) at about 1000
        status, text = request(url, b'{"dataframe_records": ' + b"[" * depth + b"]" * depth
                               + b"}")
        assert status == 400 and "nested" in text, (depth, status, text[:300])
    status, text = request(url, b"x" * (MAX_BODY_BYTES + 1))
    assert status == 413 and len(text) < 200 and str(MAX_BODY_BYTES) in text, text
    status, text = request(url, b"x" * (MAX_BODY_BYTES - 100))  # MLflow quotes it all
    assert status == 400 and len(text.encode()) <= MAX_ERROR_BYTES, (status, len(text))
    assert "characters" in json.loads(text)["message"] and "JSON" in text
    step = as_json([{**good_step(), "Q3": ["a" * 1_000_000]}])[0]
    status, text = request(url, json.dumps({"dataframe_records": [step]}).encode())
    assert status == 400 and len(text.encode()) <= MAX_ERROR_BYTES, (status, len(text))
    assert "step 0, series 'Q3': expected numbers" in text
    status, text = request(url, good.rstrip()[:-1] + b', "params": {"thresold": 0.3}}')
    assert status == 400 and "unknown params ['thresold']" in text, text
    assert request(f"{server}/health")[0] == 200
    # the model ran the code it carries, not this work tree's
    loaded = re.search(r"package step_viability from (\S+)",
                       (workspace.root / "serve-guarded.log").read_text())
    assert loaded and "step-viability-serve-" in loaded[1] and "/code/" in loaded[1], loaded


def run_guard(guard: Any, chunks: list[bytes],
              headers: list[tuple[bytes, bytes]]) -> tuple[int, bytes, dict[bytes, bytes]]:
    """One POST of ``chunks`` through an ASGI ``guard`` in process: the answer's status,
    body and headers."""
    import asyncio

    messages = [{"type": "http.request", "body": c, "more_body": i < len(chunks) - 1}
                for i, c in enumerate(chunks)]
    sent: list[dict[str, Any]] = []

    async def receive() -> dict[str, Any]:
        return messages.pop(0) if messages else {"type": "http.disconnect"}

    async def send(message: dict[str, Any]) -> None:
        sent.append(message)

    scope = {"type": "http", "method": "POST", "path": "/invocations", "headers": headers}
    asyncio.run(guard(scope, receive, send))
    body = b"".join(m.get("body", b"") for m in sent if m["type"] == "http.response.body")
    start = next(m for m in sent if m["type"] == "http.response.start")
    assert dict(start["headers"])[b"content-length"] == str(len(body)).encode()
    return start["status"], body, dict(start["headers"])


FRAME_PRINTOUT = "                   Q3  CoM_y\n0  [0.1, 0.2, ...]  [0.5, ...]\n"


def test_request_guard_in_process() -> None:
    """The guard's rules on an app that answers with what it was given: a chunked body over
    the limit (no Content-Length to check) is a 413; the Content-Type default; the error cap
    keeps the end of a message; brackets inside strings do not nest."""
    from step_viability.serving.messages import shorten
    from step_viability.serving.serve import GuardLimits, RequestGuard, nesting_depth

    async def echo(scope: Any, receive: Any, send: Any) -> None:
        message = await receive()
        body, status = message["body"], 200
        if body.startswith((b"bad", b"frame")):
            quoted = ("quoted " + "x" * 5000 + " the end" if body.startswith(b"bad") else
                      f"Failed to predict data '{FRAME_PRINTOUT * int(body[5:])}'. "
                      "\nError: unexpected series 'X'")  # how MLflow wraps the model's message
            body = json.dumps({"error_code": "BAD_REQUEST", "message": quoted}).encode()
            status = 400
        await send({"type": "http.response.start", "status": status, "headers": [
            (b"content-length", str(len(body)).encode()), *dict(scope["headers"]).items()]})
        await send({"type": "http.response.body", "body": body})

    guard = RequestGuard(echo, GuardLimits(max_body_bytes=1000, max_error_bytes=300),
                         frozenset({"threshold"}))
    status, body, _ = run_guard(guard, [b"[" + b"1," * 300, b"1" * 500, b"]"], [])
    assert status == 413 and b"1000 bytes" in body
    status, body, headers = run_guard(guard, [b'{"inputs": [1],', b' "params": {"threshold": 1}}'],
                                      [])
    assert (status, body) == (200, b'{"inputs": [1], "params": {"threshold": 1}}')
    assert headers[b"content-type"] == b"application/json"  # the app saw the default
    status, body, _ = run_guard(guard, [b'{"inputs": [1], "params": {"t\\u0068": 1}}'], [])
    assert status == 400 and b"unknown params ['th']" in body
    status, body, _ = run_guard(guard, [b"bad"], [(b"content-type", b"text/csv")])
    assert status == 400 and len(body) <= 300 and json.loads(body)["message"].endswith("the end")
    # the model's reason comes first, before MLflow's printout of the input, short or long
    for copies in (1, 40):
        status, body, _ = run_guard(guard, [b"frame%d" % copies], [])
        message = json.loads(body)["message"]
        assert status == 400 and len(body) <= 300
        assert message.startswith("unexpected series 'X' (input as MLflow read it: "), message
    assert json.loads(run_guard(guard, [b"frame1"], [])[1])["message"].endswith(
        FRAME_PRINTOUT.strip() + ")")
    assert nesting_depth(b'{"a": "[[[[{{", "b": [[1], {"c": "]]\\"[["}]}') == 3
    assert nesting_depth(b"") == 0 and nesting_depth(b"[" * 50) == 50
    # an unclosed string full of escaped quotes: linear, not a retry at every quote (that
    # took minutes for 200 kB on the event loop)
    assert nesting_depth(b'["' + b'\\"' * 100_000) == 1
    # UTF-16 would hide the params and the nesting from the byte checks
    for text in ('{"inputs": [1], "params": {"thresold": 0.3}}', "[" * 400 + '"\u0122"'):
        status, body, _ = run_guard(guard, [text.encode("utf-16-le")], [])
        assert status == 400 and b"utf-16" in body
    for limit in (10, 60, 200):
        assert len(shorten("y" * 1000 + "z", limit)) <= limit
    assert shorten("short", 10) == "short" and shorten("a" * 100 + "END", 60).endswith("END")


# --- the pipeline under DVC ------------------------------------------------------------------


@pytest.mark.slow
def test_dvc_repro_registers_once_and_a_new_family_gets_every_stage(tmp_path: Path) -> None:
    """``dvc repro`` of featurize → baseline, train, importance, ablate, tune → report →
    register → export on synthetic steps, one feature family: the alias loads, its tags hold
    the latency profile, a second repro runs nothing, so registers nothing. Then a family
    added to params.yaml the way the README says: its own branch of every per-family stage
    runs, and only its branch; it is in the metrics, the report's tables and the champion's
    candidates; removing it again removes it from all of them and leaves nothing to do."""
    params = merge(yaml.safe_load((REPO / "params.yaml").read_text()), {
        **OVERRIDES, "tuning": {"n_trials": 2, "n_startup_trials": 1, "search_trees": 5,
                                "inner_splits": 2, "bootstrap": 100,
                                "search_space": {"max_depth": [2, 8]}}})
    params["features"]["families"] = {"statistical": params["features"]["families"]["statistical"]}
    root = make_workspace(tmp_path / "repo", params)
    pipeline = yaml.safe_load((root / "dvc.yaml").read_text())
    keep = ("featurize", "baseline", "train", "importance", "ablate", "tune", "report",
            "register", "export")
    pipeline["stages"] = {name: pipeline["stages"][name] for name in keep}
    for absent in ("reports/benchmarks/label_audit.json", "${reports}/baseline",
                   "${reports}/dataset", "${reports}/holdout", "data/psv_library.parquet"):
        pipeline["stages"]["report"]["deps"].remove(absent)
    (root / "dvc.yaml").write_text(yaml.safe_dump(pipeline, sort_keys=False))
    steps, label = balanced_steps()
    write_steps(root / "data" / "steps.parquet", steps, label, planned=True)
    run_dvc(root, "repro")
    assert not ran_stages(run_dvc(root, "repro"))
    client = MlflowClient(tracking_uri=f"sqlite:///{root / 'mlflow.db'}")
    assert len(client.search_model_versions("name = 'step-viability'")) == 1
    version = client.get_model_version_by_alias("step-viability", "champion")
    assert float(version.tags["latency.p99_ms"]) > 0
    mlflow.set_tracking_uri(f"sqlite:///{root / 'mlflow.db'}")
    model = load_served_model("models:/step-viability@champion")
    held = labelled_steps(10, seed=2)[0]
    frame = pd.DataFrame([{s: step[s].tolist() for s in SERIES} for step in held])
    assert model.predict(frame)["p_stable"].between(0, 1).all()
    assert raw_steps(root / "data" / "steps.parquet", SERIES)[0]["Q3"].size == steps[0]["Q3"].size

    layout, per_family = PathTable(root), ("featurize", "train", "importance", "ablate", "tune")
    with_mine = merge(params, {"features": {"families": {
        "mine": [{"name": "mean"}, {"name": "maximum"}]}}})
    (root / "params.yaml").write_text(yaml.safe_dump(with_mine, sort_keys=False))
    ran = ran_stages(run_dvc(root, "repro"))
    assert {f"{stage}@mine" for stage in per_family} | {"report", "register"} <= ran
    assert not any(name.endswith("@statistical") or name == "baseline" for name in ran)
    assert set(json.loads(layout.metrics("mine").read_text())["metrics"]) == set(METRIC_NAMES)
    assert len(pd.read_csv(layout.oof("mine"))) == N_STEPS
    assert layout.importance("mine").is_file() and layout.shap("mine").is_file()
    assert set(json.loads(layout.ablation_metrics("mine").read_text())["arms"]) == {
        *IMPORTANCE_METHODS, "pca"}
    assert not json.loads(layout.tuning("mine").read_text())["skipped"]
    table2 = layout.report.read_text().split("## Classifiers (paper Table 2")[1].split("\n## ")[0]
    assert "mine" in table2 and "statistical" in table2
    candidates = champion_record(layout)["candidates"]
    assert sum(c["family"] == "mine" for c in candidates) == 5  # all features + 4 top-k
    shown = run_dvc(root, "metrics", "show", "--json").stdout
    assert "reports/metrics/mine.json" in shown and "reports/ablation/mine/metrics.json" in shown
    assert not ran_stages(run_dvc(root, "repro"))

    (root / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    ran = ran_stages(run_dvc(root, "repro"))
    assert {"report", "register"} <= ran and not any("@" in name for name in ran)
    assert "mine" not in layout.report.read_text()
    assert all(c["family"] != "mine" for c in champion_record(layout)["candidates"])
    assert "mine" not in run_dvc(root, "metrics", "show", "--json").stdout
    assert not ran_stages(run_dvc(root, "repro"))
    assert "changed" not in run_dvc(root, "status").stdout
    # DVC's own ignore list beside the cached OOF files is not a dependency's content
    with (root / "reports" / "oof" / ".gitignore").open("a") as ignore:
        ignore.write("/reordered.csv\n")
    assert "changed" not in run_dvc(root, "status").stdout


def test_registry_uris_and_profile_aliases():
    """The default profile owns the plain alias; another profile's alias carries its name."""
    assert profile_alias("champion", "quick") == "champion"
    assert profile_alias("champion", "paper") == "champion-paper"
    assert model_uri("step-viability", alias="champion-paper") == (
        "models:/step-viability@champion-paper")
    assert model_uri("step-viability", version=8) == "models:/step-viability/8"
    for both_or_neither in ({"alias": "champion", "version": 8}, {}):
        with pytest.raises(ValueError, match="exactly one"):
            model_uri("step-viability", **both_or_neither)


def _without_mlflow_log(err: str) -> str:
    """``err`` less MLflow's own log lines (a new store logs the creation of its tables)."""
    return "\n".join(line for line in err.splitlines() if " INFO mlflow." not in line)


def test_a_new_store_says_it_registered_the_model_not_that_it_existed(tmp_path: Path,
                                                                      capsys) -> None:
    client = MlflowClient(f"sqlite:///{tmp_path}/mlflow.db")
    source = tmp_path / "model"
    source.mkdir()
    previous = mlflow.get_tracking_uri()
    mlflow.set_tracking_uri(client.tracking_uri)
    try:
        first = register_version(client, str(source), "step-viability", {"k": "1"})
        said_first = capsys.readouterr().err
        second = register_version(client, str(source), "step-viability", {"k": "2"})
        said_second = capsys.readouterr().err
    finally:
        mlflow.set_tracking_uri(previous)
    assert "Successfully registered model 'step-viability'" in said_first
    assert "already exists" not in said_first and "already exists" in said_second
    assert (int(first.version), int(second.version)) == (1, 2)
    assert "step viability" in client.get_registered_model("step-viability").description


def test_a_missing_alias_is_one_line_naming_the_stores_aliases(tmp_path: Path, monkeypatch,
                                                               capsys, request) -> None:
    """A tiny run registers ``@champion-tiny``: serving or promoting what the store does not
    have exits with 2 and one line that names the aliases and versions it does have (no
    MLflow traceback); a new store says it has no model."""
    from step_viability.serving import promote, serve
    from step_viability.serving.registry import missing_model

    uri = f"sqlite:///{tmp_path}/mlflow.db"
    monkeypatch.setenv("MLFLOW_TRACKING_URI", uri)
    previous = mlflow.get_tracking_uri()  # an earlier test's set_tracking_uri wins over the env
    mlflow.set_tracking_uri(uri)
    request.addfinalizer(lambda: mlflow.set_tracking_uri(previous))
    client = MlflowClient(uri)
    assert "no registered model 'step-viability'" in missing_model(
        client, "models:/step-viability@champion")
    client.create_registered_model("step-viability")
    source = tmp_path / "model"
    source.mkdir()
    version = client.create_model_version("step-viability", str(source))
    client.set_registered_model_alias("step-viability", "champion-tiny", version.version)
    assert missing_model(client, "models:/step-viability@champion-tiny") is None
    assert missing_model(client, "models:/step-viability/1") is None
    assert missing_model(client, "runs:/abc/model") is None
    for argv in (["-m", "models:/step-viability@champion", "-p", "1"],
                 ["-m", "models:/step-viability/7", "-p", "1"]):
        with pytest.raises(SystemExit) as stopped:
            serve.main(argv)
        assert stopped.value.code == 2
        err = _without_mlflow_log(capsys.readouterr().err)
        assert len(err.strip().splitlines()) == 1, err
        assert "@champion-tiny (version 1)" in err and "versions: 1" in err
        assert "Traceback" not in err
    (tmp_path / "params.yaml").write_text(Path("params.yaml").read_text())
    with pytest.raises(SystemExit) as stopped:
        promote.main(["7", "--params", str(tmp_path / "params.yaml"), "--root", str(tmp_path)])
    assert stopped.value.code == 2
    err = _without_mlflow_log(capsys.readouterr().err)
    assert len(err.strip().splitlines()) == 1 and "@champion-tiny (version 1)" in err, err


def test_a_model_code_directory_does_not_stay_on_the_python_path() -> None:
    """MLflow prepends a loaded model's code directory to ``sys.path`` for good (what
    ``mlflow.pyfunc.load_model`` and ``log_model`` do); inside ``python_path_kept`` it is
    taken off again."""
    from mlflow.utils.model_utils import _add_code_to_system_path

    before = list(sys.path)
    with python_path_kept():
        _add_code_to_system_path("/a/model/code")
        assert sys.path[0] == "/a/model/code"
    assert sys.path == before
