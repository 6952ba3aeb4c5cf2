"""The champion: selection, operating point, the flat forest against scikit-learn, the
served model's input validation, the registry, and `mlflow models serve` over HTTP.

The workspace is built from synthetic steps (``features.synthetic``) whose label depends
on their raw series, through the real stages featurize → train → importance → ablate →
register, in process; held-out steps are drawn the same way and never seen by the stages.
"""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
import textwrap
import time
import urllib.error
import urllib.request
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

from conftest import VENV_BIN, make_workspace, merge, run_dvc, stage_environment
from step_viability.config import ParamsError, parse_params
from step_viability.features.synthetic import synthetic_step
from step_viability.persistence import canonical_skops, load_model, save_model
from step_viability.report.results import Layout
from step_viability.serving.artifact import load_champion
from step_viability.serving.champion import raw_steps
from step_viability.serving.classifier import StepInputError, validated_steps
from step_viability.serving.forest import flatten_forest, predict_stable
from step_viability.serving.harness import compile_harness, run_harness
from step_viability.serving.selection import (
    ALL_FEATURES,
    Candidate,
    operating_point,
    select_champion,
)
from step_viability.serving.spec import ChampionParams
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
                 "max_samples": 1000},
}
MODELING_STAGES = {
    "train": [["--name", family] for family in ("statistical", "temporal", "advanced")],
    "importance": [[]], "ablate": [[]], "register": [[]], "export": [[]],
}


def labelled_steps(n: int, seed: int) -> tuple[list[dict[str, np.ndarray]], np.ndarray]:
    """Synthetic steps and a label read off their series: stable when the swing foot lifts
    little for its forward travel and the CoM stays high (with 10% of the labels flipped)."""
    rng = np.random.default_rng(seed)
    steps = [synthetic_step(int(rng.integers(120, 320)), rng) for _ in range(n)]
    score = np.array([s["PSW_y"].max() / (np.ptp(s["PSW_x"]) + 0.05) - 2.0 * s["CoM_y"].min()
                      for s in steps])
    label = (score < np.median(score)).astype(np.int8)
    flip = rng.random(n) < 0.1
    return steps, np.where(flip, 1 - label, label).astype(np.int8)


def write_steps(path: Path, steps: list[dict[str, np.ndarray]], label: np.ndarray) -> None:
    table = pa.table({"condition_id": np.arange(len(steps), dtype=np.int64) * 7 + 3,
                      "status": np.where(label == 1, "stable", "unstable"),
                      "label": label,
                      **{s: pa.array([step[s] for step in steps], pa.list_(pa.float64()))
                         for s in SERIES}})
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path)


def featurize(root: Path) -> None:
    stage = load_stage("featurize")
    for family in ("statistical", "temporal", "advanced"):
        stage.main(["--family", family, "--params", str(root / "params.yaml"),
                    "--steps", str(root / "data" / "steps.parquet"),
                    "--out-dir", str(root / "data" / "features")])


@pytest.fixture(scope="module")
def workspace(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Layout]:
    root = tmp_path_factory.mktemp("serving") / "ws"
    root.mkdir()
    (root / "dvc.yaml").write_text("stages: {}\n")
    write_params(root, OVERRIDES)
    steps, label = labelled_steps(N_STEPS, seed=1)
    layout = Layout(root)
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


def champion_record(layout: Layout) -> dict[str, Any]:
    return json.loads((layout.root / "reports" / "serving" / "champion.json").read_text())


# --- selection and operating point ---------------------------------------------------------


def test_champion_is_the_best_top_k_candidate_with_the_fewest_sensors(workspace: Layout) -> None:
    record = champion_record(workspace)
    rows = record["candidates"]
    # the scores, recomputed from the out-of-fold predictions the stages wrote
    ablation = pd.read_csv(workspace.ablation_oof)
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
    spec, _ = load_champion(workspace.root / "models" / "champion")
    assert len(spec.columns) == 3 and spec.candidate == record["champion"]


def test_threshold_is_the_lowest_meeting_the_target_specificity(workspace: Layout) -> None:
    point = champion_record(workspace)["operating_point"]
    spec, _ = load_champion(workspace.root / "models" / "champion")
    family, method = spec.family, spec.method
    oof = pd.read_csv(workspace.ablation_oof)
    oof = oof[(oof["family"] == family) & (oof["arm"] == method)]
    unstable = oof.loc[oof["y_true"] == 0, "p_stable"].to_numpy()
    assert np.mean(unstable <= point["threshold"]) >= 0.95 == point["target_specificity"]
    lower = [t for t in np.unique(np.r_[0.0, oof["p_stable"]]) if t < point["threshold"]]
    assert all(np.mean(unstable <= t) < 0.95 for t in lower)
    assert spec.threshold == point["threshold"]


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


def test_flat_forest_equals_sklearn_on_every_held_out_row(workspace: Layout,
                                                          held_out: Any) -> None:
    spec, forest = load_champion(workspace.root / "models" / "champion")
    classifier = spec.classifier(forest)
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
        workspace: Layout, held_out: Any, tmp_path: Path) -> None:
    """The sources the export stage wrote, compiled again with gcc here."""
    sources = workspace.root / "models" / "embedded"
    for path in sources.iterdir():
        shutil.copy(path, tmp_path)
    executable = compile_harness(tmp_path)
    spec, forest = load_champion(workspace.root / "models" / "champion")
    classifier = spec.classifier(forest)
    steps = classifier.validated(held_out[0])
    expected = classifier.predict_proba(steps)
    p_c, labels = run_harness(executable, steps)
    assert np.array_equal(labels, (expected > spec.threshold).astype(int))
    assert np.max(np.abs(p_c - expected)) <= 1e-6
    check = json.loads((workspace.root / "reports" / "serving" / "embedded.json").read_text())
    assert check["labels_equal"] and check["n_steps"] == N_STEPS and check["c_us_per_step"] > 0
    assert "generated" in (sources / "step_viability.c").read_text()[:400].lower()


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
                                 ("min_samples", 151, "champion.min_samples"),
                                 ("max_samples", 450, "champion.max_samples")):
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
    write_steps(Layout(root).steps, steps, label)
    with pytest.raises(SystemExit) as stopped:
        load_stage("register").main(["--root", str(root), "--params", str(root / "params.yaml")])
    assert stopped.value.code == 2
    assert not (root / "mlflow.db").exists() and not (root / "models").exists()


# --- registry --------------------------------------------------------------------------------


def test_registry_alias_loads_and_predicts_like_the_classifier(workspace: Layout,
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
    model = mlflow.pyfunc.load_model("models:/step-viability@champion")
    frame = pd.DataFrame([{s: step[s].tolist() for s in SERIES} for step in held_out[0][:40]])
    served = model.predict(frame)
    spec, forest = load_champion(workspace.root / "models" / "champion")
    expected = spec.classifier(forest).predict_proba(
        spec.classifier(forest).validated(held_out[0][:40]))
    assert np.array_equal(served["p_stable"].to_numpy(), expected)
    assert np.array_equal(served["stable"].to_numpy(), expected > spec.threshold)
    with pytest.raises(mlflow.exceptions.MlflowException, match="unexpected series"):
        model.predict(frame.assign(extra=frame["Q3"]))


def test_served_model_loads_without_the_solver_and_modeling_stack(workspace: Layout,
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
    spec, forest = load_champion(workspace.champion_dir)
    assert answer["p"] == spec.classifier(forest).predict_step(body["dataframe_records"][0])


def test_rerunning_register_does_not_add_a_version(workspace: Layout) -> None:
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


def test_an_experiment_registers_a_version_but_leaves_the_alias(workspace: Layout) -> None:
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


def test_params_changed_since_commit_names_the_edited_keys(tmp_path: Path) -> None:
    from step_viability.tracking.runs import params_changed_since_commit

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


# --- HTTP ------------------------------------------------------------------------------------


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def request(url: str, body: bytes | None = None,
            content_type: str = "application/json") -> tuple[int, str]:
    headers = {"Content-Type": content_type} if body is not None else {}
    try:
        with urllib.request.urlopen(urllib.request.Request(url, body, headers),
                                    timeout=30) as response:
            return response.status, response.read().decode()
    except urllib.error.HTTPError as error:
        return error.code, error.read().decode()


@pytest.fixture(scope="module")
def server(workspace: Layout) -> Iterator[str]:
    """``mlflow models serve`` of the champion alias on a free loopback port."""
    port = free_port()
    environment = stage_environment(MLFLOW_TRACKING_URI=f"sqlite:///{workspace.root}/mlflow.db")
    with open(workspace.root / "serve.log", "w") as log:
        process = subprocess.Popen(
            [str(VENV_BIN / "mlflow"), "models", "serve", "-m",
             "models:/step-viability@champion", "--env-manager", "local", "-h", "127.0.0.1",
             "-p", str(port)],
            cwd=workspace.root, env=environment, stdout=log, stderr=subprocess.STDOUT,
            start_new_session=True)
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 180
        while time.monotonic() < deadline:
            assert process.poll() is None, (workspace.root / "serve.log").read_text()
            try:
                if request(f"{base}/health")[0] == 200:
                    break
            except OSError:
                pass
            time.sleep(0.5)
        else:
            pytest.fail("the server did not answer /health within 180 s")
        yield base
    finally:
        os.killpg(process.pid, 15)
        process.wait(timeout=30)


def as_json(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [{k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in r.items()}
            for r in rows]


def test_served_champion_answers_like_in_process(workspace: Layout, server: str,
                                                 held_out: Any) -> None:
    steps = held_out[0][:5]
    spec, forest = load_champion(workspace.root / "models" / "champion")
    classifier = spec.classifier(forest)
    expected = classifier.predict_proba(classifier.validated(steps))
    records = as_json(steps)
    for body in ({"dataframe_records": records},
                 {"dataframe_split": {"columns": list(SERIES),
                                      "data": [[r[s] for s in SERIES] for r in records]}},
                 {"inputs": records}):
        status, text = request(f"{server}/invocations", json.dumps(body).encode())
        assert status == 200, text
        predictions = json.loads(text)["predictions"]
        assert [p["p_stable"] for p in predictions] == pytest.approx(expected, abs=1e-12)
        assert [p["stable"] for p in predictions] == list(expected > spec.threshold)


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


def test_malformed_requests_get_4xx_with_a_message(server: str) -> None:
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


# --- the pipeline under DVC ------------------------------------------------------------------


@pytest.mark.slow
def test_dvc_repro_registers_once(tmp_path: Path) -> None:
    """``dvc repro`` of featurize → … → register → export on synthetic steps: the alias loads,
    its tags hold the latency profile, and a second repro runs nothing, so registers nothing
    (a rerun of the stage itself adding no version is checked in process above)."""
    params = merge(yaml.safe_load((REPO / "params.yaml").read_text()),
                   {**OVERRIDES, "tuning": {"n_trials": 0}})
    root = make_workspace(tmp_path / "repo", params)
    pipeline = yaml.safe_load((root / "dvc.yaml").read_text())
    pipeline["stages"]["train"]["foreach"].pop("initial")
    keep = ("featurize", "train", "importance", "ablate", "register", "export")
    pipeline["stages"] = {name: pipeline["stages"][name] for name in keep}
    (root / "dvc.yaml").write_text(yaml.safe_dump(pipeline, sort_keys=False))
    steps, label = labelled_steps(N_STEPS, seed=1)
    write_steps(root / "data" / "steps.parquet", steps, label)
    run_dvc(root, "repro")
    assert "Running stage" not in run_dvc(root, "repro").stdout
    client = MlflowClient(tracking_uri=f"sqlite:///{root / 'mlflow.db'}")
    assert len(client.search_model_versions("name = 'step-viability'")) == 1
    version = client.get_model_version_by_alias("step-viability", "champion")
    assert float(version.tags["latency.p99_ms"]) > 0
    mlflow.set_tracking_uri(f"sqlite:///{root / 'mlflow.db'}")
    model = mlflow.pyfunc.load_model("models:/step-viability@champion")
    held = labelled_steps(10, seed=2)[0]
    frame = pd.DataFrame([{s: step[s].tolist() for s in SERIES} for step in held])
    assert model.predict(frame)["p_stable"].between(0, 1).all()
    assert raw_steps(root / "data" / "steps.parquet", SERIES)[0]["Q3"].size == steps[0]["Q3"].size
