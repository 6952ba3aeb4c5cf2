"""MLflow tracking against a real SQLite store: stages are separate processes, as under
DVC, and must meet under one parent run per pipeline execution."""

from __future__ import annotations

import hashlib
import importlib.util
import json
import os
import subprocess
import sys
import time
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
import pytest
from mlflow import MlflowClient
from mlflow.entities import Run

from step_viability.compute.params import ComputeParams
from step_viability.tracking.runs import (
    EXPERIMENT_NAME_TAG,
    RUN_KIND_TAG,
    STAGE_TAG,
    PipelineExecution,
    RunRecord,
    child_run,
    log_json_artifact,
    log_metrics,
    pipeline_key,
    process_resources,
    run_record_path,
    source_is_dirty,
    stage_run,
)
from step_viability.tracking.store import repository_root, tracking_uri

TESTS_DIR = Path(__file__).resolve().parent
FAMILIES = ("initial", "tsfresh")
PARAMS_YAML = "compute:\n  n_workers: 2\nbalance:\n  n_per_class: 250\n"


def run_stage(stage_name: str, fail: bool) -> None:
    """Entry point of the stage subprocesses: a stage run with metrics, nested per-family
    runs and a JSON artifact; raises at the end when ``fail``."""
    with stage_run(stage_name, params={"balance": {"n_per_class": 250},
                                       "compute": ComputeParams(n_workers=2)},
                   tags={"owner": "tests"}):
        log_metrics({"counts": {"stable": np.int64(3), "unstable": 2}, "stable_fraction": 0.6})
        for family in FAMILIES:
            with child_run(family, params={"family": family}):
                log_metrics({"accuracy": 0.5 + 0.1 * FAMILIES.index(family)})
        log_json_artifact({"n_rows": np.int64(5)}, "summary.json")
        if fail:
            raise RuntimeError("injected stage failure")


def start_stage(stage_name: str, cwd: Path, fail: bool = False,
                **env: str) -> subprocess.Popen[str]:
    """Start :func:`run_stage` in a fresh process, in ``cwd``, with a clean MLflow/DVC
    environment plus ``env``."""
    clean = {key: value for key, value in os.environ.items()
             if not key.startswith(("MLFLOW_", "DVC_"))}
    path = os.pathsep.join(filter(None, [str(TESTS_DIR), os.environ.get("PYTHONPATH")]))
    return subprocess.Popen(
        [sys.executable, "-c", "import sys, test_tracking; "
         "test_tracking.run_stage(sys.argv[1], sys.argv[2] == 'fail')",
         stage_name, "fail" if fail else "ok"],
        cwd=cwd, env={**clean, "PYTHONPATH": path, **env}, text=True,
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
    )


def finish(process: subprocess.Popen[str]) -> tuple[int, str]:
    output, _ = process.communicate(timeout=180)
    return process.returncode, output


def make_workspace(directory: Path, params_yaml: str = PARAMS_YAML) -> Path:
    directory.mkdir(parents=True, exist_ok=True)
    (directory / "dvc.yaml").write_text("stages: {}\n")
    (directory / "params.yaml").write_text(params_yaml)
    return directory


def runs_by_kind(root: Path) -> dict[str, list[Run]]:
    client = MlflowClient(tracking_uri(root))
    experiment = client.get_experiment_by_name("step-viability")
    runs: dict[str, list[Run]] = {}
    for run in client.search_runs([experiment.experiment_id]):
        runs.setdefault(run.data.tags["run_kind"], []).append(run)
    return runs


def test_stage_processes_share_one_parent_and_record_their_runs(tmp_path: Path) -> None:
    workspace = make_workspace(tmp_path / "repo")
    (workspace / "stages").mkdir()
    # Both start at once on a store that does not exist yet.
    processes = [start_stage("label", workspace / "stages"), start_stage("balance", workspace)]
    for process in processes:
        returncode, output = finish(process)
        assert returncode == 0, output

    runs = runs_by_kind(workspace)
    assert [len(runs[kind]) for kind in ("pipeline", "stage", "child")] == [1, 2, 4]
    parent = runs["pipeline"][0]
    assert parent.info.status == "FINISHED"
    assert parent.data.tags["pipeline_key"] == pipeline_key(workspace)
    stages = {run.data.tags["stage"]: run for run in runs["stage"]}
    assert sorted(stages) == ["balance", "label"]
    client = MlflowClient(tracking_uri(workspace))
    assert [a.path for a in client.list_artifacts(parent.info.run_id)] == ["params.yaml"]
    assert parent.data.params == {
        "params_yaml_sha256": hashlib.sha256(PARAMS_YAML.encode()).hexdigest(),
        "profile": "None", "families": "", "dirty": "false"}
    # mlflow ui opens the experiment on its training runs, not on the GenAI view
    experiment = client.get_experiment(parent.info.experiment_id)
    assert experiment.tags["mlflow.experimentKind"] == "custom_model_development"

    for name, run in stages.items():
        assert run.data.tags["mlflow.parentRunId"] == parent.info.run_id
        assert run.data.tags["owner"] == "tests"
        assert run.data.params == {"balance.n_per_class": "250", "compute.n_workers": "2",
                                   "compute.retries": "2", "compute.shard_size": "64",
                                   "compute.scheduler_address": "None"}
        resources = {k: v for k, v in run.data.metrics.items() if k.startswith("resources.")}
        assert {k: v for k, v in run.data.metrics.items() if k not in resources} == {
            "counts.stable": 3.0, "counts.unstable": 2.0, "stable_fraction": 0.6}
        # the stage process's wall time and peak memory (a Python process with mlflow: tens
        # of MB at least, and it has run for longer than its imports)
        assert set(resources) == {"resources.wall_s", "resources.cpu_s",
                                  "resources.peak_rss_mb", "resources.peak_child_rss_mb"}
        assert 0.1 < resources["resources.wall_s"] < 180
        assert resources["resources.cpu_s"] > 0
        assert 30 < resources["resources.peak_rss_mb"] < 4000
        record = RunRecord.read(workspace / "reports" / "runs" / f"{name}.json")
        assert record == RunRecord(
            stage=name, run_id=run.info.run_id, parent_run_id=parent.info.run_id,
            experiment_id=run.info.experiment_id, experiment_name="step-viability",
            pipeline_key=parent.data.tags["pipeline_key"], tracking_uri="sqlite:///mlflow.db")
        summary = client.download_artifacts(run.info.run_id, "summary.json", str(tmp_path))
        assert json.loads(Path(summary).read_text()) == {"n_rows": 5}
        children = [child for child in runs["child"]
                    if child.data.tags["mlflow.parentRunId"] == run.info.run_id]
        assert sorted(child.data.params["family"] for child in children) == sorted(FAMILIES)
        assert all(set(child.data.metrics) == {"accuracy"} for child in children)
        assert all(child.data.tags["stage"] == name for child in children)
    assert not (workspace / "stages" / "mlflow.db").exists()
    # benchmarks/stage_resources.py reads them back per stage, for reports/paper/stages.json
    module = load_stage_resources()
    record = module.pipeline_resources(client)
    assert set(record["stages"]) == {"balance", "label"}
    assert all(s["wall_s"] > 0 and s["peak_rss_mb"] > 30 and s["status"] == "FINISHED"
               for s in record["stages"].values())
    assert record["pipeline_wall_s"] > 0 and record["params"]["dirty"] == "false"
    # a run stopped on purpose: the pause log's overlap with each run is taken off
    label = record["stages"]["label"]
    span = label["end_ms"] - label["start_ms"]
    stop, cont = label["start_ms"] + span / 4, label["end_ms"] + 60_000  # past its end
    def iso(ms: float) -> str:
        return datetime.fromtimestamp(ms / 1000, tz=UTC).isoformat().replace("+00:00", "Z")
    log = tmp_path / "pauses.log"
    log.write_text(f"{iso(stop)} STOP measuring\n{iso(cont)} CONT\n")
    paused = module.pipeline_resources(client, pauses=module.read_pauses(log))
    label = paused["stages"]["label"]
    assert label["paused_s"] == pytest.approx(0.75 * span / 1000, abs=2e-3)
    assert label["running_wall_s"] == pytest.approx(label["wall_s"] - label["paused_s"])
    assert paused["pipeline_paused_s"] >= label["paused_s"]
    assert paused["pipeline_running_wall_s"] == pytest.approx(
        paused["pipeline_wall_s"] - paused["pipeline_paused_s"])
    log.write_text(f"{iso(stop)} STOP\n")
    with pytest.raises(ValueError, match="no CONT"):
        module.read_pauses(log)


def load_stage_resources():  # benchmarks/ is not a package
    script = Path(__file__).resolve().parents[1] / "benchmarks" / "stage_resources.py"
    spec = importlib.util.spec_from_file_location("stage_resources", script)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_stage_resources_joins_a_killed_attempt_to_the_run_that_resumed_it(
    tmp_path: Path,
) -> None:
    """A kill leaves a pipeline parent and its label run unfinished; the rerun of the same
    experiment opens a new parent. ``n_attempts=2`` joins them: the from-empty wall time
    spans both, each without its pauses, and the killed run ends where the rerun starts,
    not where its own stage is run again."""
    client = MlflowClient(tracking_uri(tmp_path))
    experiment_id = client.create_experiment("step-viability")
    t0 = 1_800_000_000_000

    def parent(start: int, name: str = "paper-empty") -> str:
        return client.create_run(experiment_id, start_time=start, tags={
            RUN_KIND_TAG: "pipeline", EXPERIMENT_NAME_TAG: name}).info.run_id

    def stage(parent_id: str, name: str, start: int, end: int | None) -> None:
        run = client.create_run(experiment_id, start_time=start, tags={
            RUN_KIND_TAG: "stage", STAGE_TAG: name, "mlflow.parentRunId": parent_id})
        if end is not None:
            client.log_metric(run.info.run_id, "resources.wall_s", (end - start) / 1000)
            client.log_metric(run.info.run_id, "resources.peak_rss_mb", 100.0)
            client.set_terminated(run.info.run_id, "FINISHED", end_time=end)

    stage(parent(t0 - 900_000), "label", t0 - 800_000, t0 - 200_000)  # an earlier execution
    killed = parent(t0)
    stage(killed, "conditions", t0, t0 + 10_000)
    stage(killed, "label", t0 + 10_000, None)  # killed 1,000 s in, while stopped
    resumed = parent(t0 + 1_500_000)
    stage(resumed, "conditions", t0 + 1_500_000, t0 + 1_520_000)  # run again first
    stage(resumed, "label", t0 + 1_520_000, t0 + 1_820_000)
    stage(resumed, "balance", t0 + 1_820_000, t0 + 1_830_000)

    module = load_stage_resources()
    record = module.pipeline_resources(client, "paper-empty", n_attempts=2)
    assert record["attempt_run_ids"] == [killed, resumed]
    label = record["stages"]["label"]
    assert label["wall_s"] == 300 and label["attempts_wall_s"] == 300 + 1490
    assert label["earlier_attempts"] == [{"start_ms": t0 + 10_000, "end_ms": t0 + 1_500_000,
                                          "status": "RUNNING", "wall_s": 1490.0}]
    assert record["stages"]["conditions"]["attempts_wall_s"] == 20 + 10
    assert set(record["stages"]) == {"conditions", "label", "balance"}
    assert record["pipeline_wall_s"] == 1830
    # stopped 1,010 s after the start until the rerun: that gap is not running time
    def iso(ms: float) -> str:
        return datetime.fromtimestamp(ms / 1000, tz=UTC).isoformat().replace("+00:00", "Z")
    log = tmp_path / "pauses.log"
    log.write_text(f"{iso(t0 + 1_010_000)} STOP\n{iso(t0 + 1_500_000)} CONT killed, rerun\n")
    paused = module.pipeline_resources(client, "paper-empty", module.read_pauses(log), 2)
    assert paused["stages"]["label"]["attempts_running_wall_s"] == 300 + 1000
    assert paused["pipeline_running_wall_s"] == 1830 - 490
    # one attempt is the latest parent alone; more than there are is an error
    latest = module.pipeline_resources(client, "paper-empty")
    assert latest["attempt_run_ids"] == [resumed]
    assert "earlier_attempts" not in latest["stages"]["label"]
    with pytest.raises(SystemExit, match="4 attempts asked, 3 pipeline runs"):
        module.pipeline_resources(client, "paper-empty", n_attempts=4)


def test_queued_experiment_logs_to_the_dvc_root_store_and_records_failure(
    tmp_path: Path,
) -> None:
    root = make_workspace(tmp_path / "repo")
    experiment_dir = make_workspace(root / ".dvc" / "tmp" / "exps" / "tmp1",
                                    PARAMS_YAML.replace("250", "4000"))
    returncode, output = finish(start_stage("label", experiment_dir, fail=True,
                                            DVC_ROOT=str(root), DVC_EXP_NAME="paper-scale"))
    assert returncode != 0
    assert "injected stage failure" in output

    assert (root / "mlflow.db").exists()
    assert not (experiment_dir / "mlflow.db").exists()
    runs = runs_by_kind(root)
    parent, stage = runs["pipeline"][0], runs["stage"][0]
    assert parent.data.tags["dvc_exp_name"] == "paper-scale"
    assert parent.info.run_name.startswith("pipeline paper-scale")
    assert (stage.info.status, parent.info.status) == ("FAILED", "FAILED")
    assert stage.data.metrics["resources.wall_s"] > 0  # a failed stage says what it used
    record = RunRecord.read(experiment_dir / "reports" / "runs" / "label.json")
    assert (record.run_id, record.parent_run_id) == (stage.info.run_id, parent.info.run_id)
    experiment = MlflowClient(tracking_uri(root)).get_experiment(record.experiment_id)
    assert experiment.artifact_location == (root / "mlartifacts").as_uri()


def test_tracking_uri_is_absolute_and_honours_dvc_root(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    workspace = make_workspace(tmp_path / "repo")
    (workspace / "src" / "deep").mkdir(parents=True)
    monkeypatch.chdir(workspace / "src" / "deep")
    monkeypatch.delenv("DVC_ROOT", raising=False)
    assert repository_root() == workspace
    assert tracking_uri() == f"sqlite:///{workspace}/mlflow.db"
    assert tracking_uri().startswith("sqlite:////")
    assert run_record_path("train@initial") == workspace / "reports/runs/train@initial.json"

    elsewhere = tmp_path / "real-root"
    monkeypatch.setenv("DVC_ROOT", str(elsewhere))
    assert tracking_uri() == f"sqlite:///{elsewhere}/mlflow.db"

    monkeypatch.delenv("DVC_ROOT")
    monkeypatch.chdir(tmp_path)
    with pytest.raises(FileNotFoundError, match="dvc.yaml"):
        tracking_uri()


def test_pipeline_key_changes_with_params_and_experiment_only(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("DVC_EXP_NAME", raising=False)
    first = make_workspace(tmp_path / "a")
    twin = make_workspace(tmp_path / "b")
    baseline = pipeline_key(first)
    assert pipeline_key(twin) == baseline  # same commit (none), params and experiment
    monkeypatch.setenv("DVC_EXP_NAME", "exp-1")
    assert pipeline_key(first) != baseline
    monkeypatch.delenv("DVC_EXP_NAME")
    (twin / "params.yaml").write_text(PARAMS_YAML.replace("250", "251"))
    assert pipeline_key(twin) != baseline


def test_parent_summary_names_profile_families_and_a_dirty_source(tmp_path: Path) -> None:
    """The parent's params say what ran: a params hash, the profile, the families, and
    whether the code or pipeline differed from the commit (the pipeline's outputs do not
    count)."""
    workspace = make_workspace(tmp_path / "repo", "profile: quick\nfeatures:\n  families:\n"
                               "    statistical: []\n    mine: []\n")
    (workspace / "src").mkdir()
    (workspace / "src" / "code.py").write_text("x = 1\n")
    (workspace / "reports").mkdir()
    (workspace / "reports" / "out.json").write_text("{}\n")
    git = ["git", "-C", str(workspace), "-c", "user.name=t", "-c", "user.email=t@t.invalid"]
    for command in (["init", "-q"], ["add", "-A"], ["commit", "-q", "-m", "c"]):
        subprocess.run([*git, *command], check=True, capture_output=True)
    summary = PipelineExecution.of(workspace).summary()
    assert {k: summary[k] for k in ("profile", "families", "dirty")} == {
        "profile": "quick", "families": "statistical,mine", "dirty": "false"}
    (workspace / "reports" / "out.json").write_text('{"changed": 1}\n')
    (workspace / "params.yaml").write_text("profile: paper\n")  # an experiment's -S
    assert not source_is_dirty(workspace)
    (workspace / "src" / "new_module.py").write_text("y = 1\n")  # not yet added
    assert source_is_dirty(workspace)
    (workspace / "src" / "new_module.py").unlink()
    key = pipeline_key(workspace)
    (workspace / "src" / "code.py").write_text("x = 2\n")
    assert source_is_dirty(workspace)
    assert PipelineExecution.of(workspace).summary()["dirty"] == "true"
    assert pipeline_key(workspace) == key  # dirtiness is recorded, it does not split a pipeline


def test_logging_helpers_refuse_misuse() -> None:
    with pytest.raises(RuntimeError, match="inside stage_run"), child_run("orphan"):
        pass
    with pytest.raises(TypeError, match="'counts.stable' is not a number"):
        log_metrics({"counts": {"stable": "three"}})


def test_a_store_made_before_gets_the_experiment_kind(tmp_path: Path) -> None:
    from step_viability.tracking.store import EXPERIMENT_NAME, ensure_experiment

    client = MlflowClient(f"sqlite:///{tmp_path / 'mlflow.db'}")
    old = client.create_experiment(EXPERIMENT_NAME)
    assert "mlflow.experimentKind" not in client.get_experiment(old).tags
    assert ensure_experiment(client, tmp_path) == old
    assert client.get_experiment(old).tags["mlflow.experimentKind"] == "custom_model_development"


def test_process_resources_counts_the_cpu_of_a_running_child() -> None:
    """A child that has burnt 0.5 s of CPU and still runs (a joblib worker, say) is in
    ``cpu_s``: a count of this process alone would miss it."""
    spin = ("import sys, time\n"
            "while time.process_time() < 0.5: pass\n"
            "print('done', flush=True); sys.stdin.read()")
    before = process_resources()["cpu_s"]
    own = time.process_time()
    child = subprocess.Popen([sys.executable, "-c", spin], stdin=subprocess.PIPE,
                             stdout=subprocess.PIPE, text=True)
    try:
        assert child.stdout.readline().strip() == "done"
        counted = process_resources()["cpu_s"] - before - (time.process_time() - own)
    finally:
        child.communicate("")
    assert counted >= 0.4  # psutil reads CPU times in clock ticks
