"""The dataset stages end to end, for real: PSV solves on Dask (a LocalCluster and a
``dask scheduler`` + two ``dask worker`` processes), MLflow in a SQLite store, ``dvc repro``
in a throw-away git repository, SIGKILL and resume, injected faults.

Parameters are the repository's with ``conftest.TINY_OVERRIDES``: six labelled conditions,
a coarse transcription, a small grid.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest
import yaml
from mlflow import MlflowClient

from conftest import make_workspace, stage_environment, tiny_params
from step_viability.compute.faults import FAULT_DIR_ENV, FAULTS_ENV
from step_viability.compute.params import ComputeParams
from step_viability.config import load_params
from step_viability.dataset.holdout import (
    HOLDOUT_ID,
    label_holdout,
    sample_holdout_states,
    shared_states,
    table_states,
)
from step_viability.dataset.label_run import label_pool, label_report
from step_viability.dataset.schema import LABELS_SCHEMA, STEPS_SCHEMA
from step_viability.dataset.selection import CoverageGrid
from step_viability.dataset.steps import select_steps, write_steps
from step_viability.psv.outcome import CAUSES
from step_viability.robot.model import build_model
from step_viability.serving.champion import fall_rule
from step_viability.serving.falls import visible_fall
from step_viability.stats import inverse_sampling_interval
from step_viability.tracking.store import tracking_uri
from step_viability.workspace import write_table

DVC = str(Path(sys.executable).with_name("dvc"))
# The dataset stages and the featurize stage that reads their table. The modeling stages
# downstream need more steps than the tests label (5-fold CV), so they are not targeted.
TARGETS = ["featurize"]
DEADLINE_S = 600.0  # a guard against hanging, not a performance assertion


def sha256_of(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def run(command: list[str], cwd: Path, **env: str) -> subprocess.CompletedProcess[str]:
    result = subprocess.run(command, cwd=cwd, env=stage_environment(**env), text=True,
                            capture_output=True, timeout=DEADLINE_S)
    assert result.returncode == 0, f"{command} failed:\n{result.stdout}\n{result.stderr}"
    return result


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    """A workspace after one uninterrupted ``dvc repro featurize`` (conditions, label,
    balance and featurize@*), and that command's output."""
    workspace = make_workspace(tmp_path_factory.mktemp("reference"), tiny_params())
    return workspace, run([DVC, "repro", *TARGETS], workspace).stdout


def test_dvc_repro_twice_does_nothing_the_second_time(reference: tuple[Path, str]) -> None:
    workspace, first = reference
    for stage in ("conditions", "label", "balance", "featurize@statistical"):
        assert f"Running stage '{stage}'" in first
    steps = pq.read_table(workspace / "data" / "steps.parquet")
    assert steps.schema.equals(STEPS_SCHEMA)
    assert len(steps) >= 2 and set(steps["label"].to_pylist()) == {0, 1}
    assert steps["label"].to_pylist().count(0) == steps["label"].to_pylist().count(1)
    assert all(len(q3) == n for q3, n in zip(steps["Q3"].to_pylist(),
                                              steps["n_samples"].to_pylist(), strict=True))

    second = run([DVC, "repro", *TARGETS], workspace).stdout
    assert "Running stage" not in second, second
    status = run([DVC, "status", *TARGETS], workspace).stdout
    assert "Data and pipelines are up to date" in status, status


def test_the_labeller_fingerprint_is_the_one_the_label_stage_wrote(
        reference: tuple[Path, str]) -> None:
    """What a benchmark records as ``label_fingerprint`` is the fingerprint of the label
    stage's shards, and another setting gives another one."""
    from step_viability.dataset.fingerprint import labeller_fingerprint

    workspace, _ = reference
    params = load_params(workspace / "params.yaml")
    layout = params.layout(workspace)
    written = json.loads((layout.label_shards / "manifest.json").read_text())["fingerprint"]
    assert labeller_fingerprint(params.psv, params.dataset.grid, layout.plan_library) == written
    other = params.psv.model_copy(update={"margin_tolerance": 2 * params.psv.margin_tolerance})
    assert labeller_fingerprint(other, params.dataset.grid, layout.plan_library) != written


def test_the_served_fall_rule_rejects_none_of_the_stable_balanced_steps(
        reference: tuple[Path, str]) -> None:
    """On real PSV labels: the rule the register stage computes from steps.parquet has as
    tolerances the largest excess of the stable steps over each series' bounds (0 if none
    crosses), small (the certificates meet the bounds at their nodes: they cross between them
    only), and catches none of them."""
    workspace, _ = reference
    psv = load_params(workspace / "params.yaml").psv
    steps_path = workspace / "data" / "steps.parquet"
    rule = fall_rule(steps_path, psv.trunk_range, psv.min_com_height)
    assert (rule.trunk_range, rule.min_com_height) == (psv.trunk_range, psv.min_com_height)
    rows = pq.read_table(steps_path, columns=["label", "Q3", "CoM_y"]).to_pylist()
    stable = [{s: np.array(r[s]) for s in ("Q3", "CoM_y")} for r in rows if r["label"] == 1]
    assert stable
    (lo, hi), h_min = psv.trunk_range, psv.min_com_height
    trunk = [max(p["Q3"].max() - hi, lo - p["Q3"].min()) for p in stable]
    com = [h_min - p["CoM_y"].min() for p in stable]
    assert (rule.tolerance, rule.com_height_tolerance) == (max(0.0, *trunk), max(0.0, *com))
    assert rule.tolerance < 0.02 and rule.com_height_tolerance < 0.005
    assert [visible_fall(step, rule) for step in stable] == [None] * len(stable)


def test_one_parent_run_with_a_child_per_stage(reference: tuple[Path, str]) -> None:
    workspace, _ = reference
    client = MlflowClient(tracking_uri(workspace))
    experiment = client.get_experiment_by_name("step-viability")
    runs = client.search_runs([experiment.experiment_id])
    parents = [r for r in runs if r.data.tags.get("run_kind") == "pipeline"]
    stages = {r.data.tags["stage"]: r for r in runs if r.data.tags.get("run_kind") == "stage"}
    assert len(parents) == 1
    assert {"conditions", "label", "balance"} <= set(stages)
    assert {r.data.tags["mlflow.parentRunId"] for r in stages.values()} == {parents[0].info.run_id}
    conditions, label = stages["conditions"].data, stages["label"].data
    assert conditions.metrics["pool_size"] > 0
    assert conditions.params["dataset.grid.max_speed"] == "6.0"
    assert label.metrics["n_labelled"] == 6
    assert sum(label.metrics[f"counts.{s}"] for s in ("stable", "unstable", "failed")) == 6
    assert label.params["psv.intervals_per_step"] == "6"
    artifacts = {a.path for a in client.list_artifacts(stages["label"].info.run_id)}
    assert {"solver_time.png", "labels.json", "solver_time.json"} <= artifacts
    assert (workspace / "reports" / "dataset" / "solver_time.png").stat().st_size > 1000
    record = (workspace / "reports" / "runs" / "label.json").read_text()
    assert stages["label"].info.run_id in record


def test_a_second_profile_writes_its_results_beside_the_first_and_reuses_the_shards(
        reference: tuple[Path, str], tmp_path: Path) -> None:
    """``-S profile=… -S reports=…`` through ``dvc.yaml``'s ``${reports}``: a copy of the
    reference workspace run on a second profile (the same six conditions, results under
    ``reports/second``) labels nothing anew, writes its results there and leaves the first
    profile's results as they were; a mismatched ``reports`` stops before any work."""
    reference_dir, _ = reference
    workspace = tmp_path / "ws"
    shutil.copytree(reference_dir, workspace, symlinks=True,
                    ignore=shutil.ignore_patterns("mlflow.db", "mlartifacts"))
    first = {p.relative_to(workspace): sha256_of(p)
             for p in sorted((workspace / "reports").rglob("*")) if p.is_file()}
    params = yaml.safe_load((workspace / "params.yaml").read_text())
    params["profiles"]["second"] = {**params["profiles"]["tiny"], "reports": "reports/second"}
    (workspace / "params.yaml").write_text(yaml.safe_dump(params | {"profile": "second"}))
    stopped = subprocess.run([DVC, "repro", *TARGETS], cwd=workspace, text=True,
                             capture_output=True, env=stage_environment(), timeout=DEADLINE_S)
    assert stopped.returncode != 0 and "-S reports=reports/second" in stopped.stderr + \
        stopped.stdout
    (workspace / "params.yaml").write_text(yaml.safe_dump(
        params | {"profile": "second", "reports": "reports/second"}))
    second = run([DVC, "repro", *TARGETS], workspace).stdout
    assert "(6 resumed from shards, 0 computed)" in second, second
    ours = json.loads((reference_dir / "reports" / "dataset" / "labels.json").read_text())
    theirs = json.loads((workspace / "reports/second/dataset/labels.json").read_text())
    assert theirs == ours
    assert (workspace / "reports/second/runs/featurize@statistical.json").is_file()
    assert {p.relative_to(workspace): sha256_of(p)
            for p in sorted((workspace / "reports").rglob("*"))
            if p.is_file() and "second" not in p.parts} == first
    assert sha256_of(workspace / "data/labels.parquet") == \
        sha256_of(reference_dir / "data/labels.parquet")
    status = run([DVC, "status", *TARGETS], workspace).stdout
    assert "Data and pipelines are up to date" in status, status


def test_sigkill_then_rerun_gives_the_uninterrupted_file(reference: tuple[Path, str],
                                                         tmp_path: Path) -> None:
    reference_dir, _ = reference
    workspace = make_workspace(tmp_path, tiny_params())
    run([sys.executable, "stages/conditions.py"], workspace)
    run([sys.executable, "stages/library.py", "--no-progress"], workspace)
    shards = workspace / "data" / "labels" / "shards"
    log = open(workspace / "label.log", "w")  # noqa: SIM115 (closed below)
    stage = subprocess.Popen([sys.executable, "stages/label.py", "--no-progress"], cwd=workspace,
                             env=stage_environment(), stdout=log, stderr=subprocess.STDOUT,
                             start_new_session=True)
    try:
        deadline = time.monotonic() + DEADLINE_S
        while len(list(shards.glob("shard-*.parquet"))) < 2:
            assert stage.poll() is None, (workspace / "label.log").read_text()
            assert time.monotonic() < deadline
            time.sleep(0.05)
        os.killpg(stage.pid, signal.SIGKILL)  # the stage and its LocalCluster
        stage.wait(timeout=60)
    finally:
        log.close()
    n_done = len(list(shards.glob("shard-*.parquet")))
    assert 2 <= n_done < 6
    assert not (workspace / "data" / "labels.parquet").exists()

    resumed = run([sys.executable, "stages/label.py", "--no-progress"], workspace).stdout
    assert f"({n_done} resumed from shards, {6 - n_done} computed)" in resumed
    labels = workspace / "data" / "labels.parquet"
    assert sha256_of(labels) == sha256_of(reference_dir / "data" / "labels.parquet")
    ids = pq.read_table(labels)["condition_id"].to_pylist()
    assert ids == sorted(set(ids)) and len(ids) == 6


def test_labels_through_a_scheduler_address_equal_the_local_ones(
    reference: tuple[Path, str], dask_address: str, tmp_path: Path
) -> None:
    workspace, _ = reference
    params = load_params(workspace / "params.yaml")
    pool = pq.read_table(workspace / "data" / "conditions.parquet")
    local = pq.read_table(workspace / "data" / "labels.parquet")
    ids = local["condition_id"].to_numpy()[:4]
    remote = label_pool(pool, ids, params.psv, params.dataset.grid,
                        ComputeParams(scheduler_address=dask_address, shard_size=3),
                        tmp_path / "shards", tmp_path / "labels.parquet",
                        tmp_path / "timing.parquet", progress=False,
                        library_path=workspace / "data" / "psv_library.parquet")
    assert remote.summary.n_computed == 4
    write_table(local.filter(pc.is_in(local["condition_id"], pa.array(ids))),
                tmp_path / "local.parquet", LABELS_SCHEMA)
    assert sha256_of(tmp_path / "labels.parquet") == sha256_of(tmp_path / "local.parquet")
    assert pq.read_schema(tmp_path / "labels.parquet").equals(LABELS_SCHEMA)


def test_a_stopped_label_run_writes_the_prefix_and_names_the_class_that_stopped_it(
    reference: tuple[Path, str], tmp_path: Path
) -> None:
    """The reference rows in reverse id order with a stop at one row of each class: from
    the reference's shards (no cluster, nothing solved), the shortest such prefix is
    written, its last row's class is ``stopping_class``, and the report's interval is the
    inverse-sampling one of that class."""
    workspace, _ = reference
    params = load_params(workspace / "params.yaml")
    pool = pq.read_table(workspace / "data" / "conditions.parquet")
    local = pq.read_table(workspace / "data" / "labels.parquet").to_pylist()
    order = [row["condition_id"] for row in reversed(local)]
    status = {row["condition_id"]: row["status"] for row in local}
    seen: list[str] = []
    for condition_id in order:
        seen.append(status[condition_id])
        if {"stable", "unstable"} <= set(seen):
            break
    prefix = order[:len(seen)]
    shutil.copytree(workspace / "data" / "labels" / "shards", tmp_path / "shards")
    run = label_pool(pool, np.array(order), params.psv, params.dataset.grid,
                     ComputeParams(scheduler_address="tcp://127.0.0.1:9"), tmp_path / "shards",
                     tmp_path / "labels.parquet", tmp_path / "timing.parquet", progress=False,
                     stop_at_n_per_class=1,
                     library_path=workspace / "data" / "psv_library.parquet")
    assert (run.summary.n_computed, run.stopping_class) == (0, seen[-1])
    assert pq.read_table(tmp_path / "labels.parquet")["condition_id"].to_pylist() == \
        sorted(prefix)
    report = label_report(tmp_path / "labels.parquet", pool, "uniform", "S1_dCoM_y",
                          (-0.6, -0.2), 2, run.stopping_class)
    assert report["stopping_class"] == seen[-1]
    decided = seen.count("stable") + seen.count("unstable")
    low, high = inverse_sampling_interval(1, decided)
    assert report["stable_fraction_ci95"] == (
        [low, high] if seen[-1] == "stable" else [1 - high, 1 - low])


def test_a_retried_fault_heals_and_a_permanent_one_is_a_failed_row_balance_drops(
    reference: tuple[Path, str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    workspace, _ = reference
    params = load_params(workspace / "params.yaml")
    pool = pq.read_table(workspace / "data" / "conditions.parquet")
    local = pq.read_table(workspace / "data" / "labels.parquet")
    ids = local["condition_id"].to_numpy()[:3]
    healed, broken, untouched = (int(i) for i in ids)
    attempts = tmp_path / "attempts"
    attempts.mkdir()
    monkeypatch.delenv("DASK_SCHEDULER_ADDRESS", raising=False)
    monkeypatch.setenv(FAULTS_ENV, f"once={healed};always={broken}")
    monkeypatch.setenv(FAULT_DIR_ENV, str(attempts))
    labels_path = tmp_path / "labels.parquet"
    label_pool(pool, ids, params.psv, params.dataset.grid,
               ComputeParams(n_workers=2, retries=2, shard_size=1), tmp_path / "shards",
               labels_path, tmp_path / "timing.parquet", progress=False,
               library_path=workspace / "data" / "psv_library.parquet")

    def attempts_of(condition_id: int) -> int:
        return len(list(attempts.glob(f"{condition_id}-*")))

    assert (attempts_of(healed), attempts_of(broken), attempts_of(untouched)) == (2, 3, 0)
    rows = {row["condition_id"]: row for row in pq.read_table(labels_path).to_pylist()}
    expected = {row["condition_id"]: row for row in local.to_pylist()}
    assert rows[healed] == expected[healed]  # the retry gave the fault-free row
    assert rows[untouched] == expected[untouched]
    assert rows[broken]["status"] == "failed" and rows[broken]["label"] is None
    assert "InjectedFaultError: injected fault, condition" in rows[broken]["error"]
    assert "gave up after 3 attempts" in rows[broken]["error"]

    report = label_report(labels_path, pool, "uniform", "S1_dCoM_y", (-0.6, -0.2), 2)
    assert report["counts"]["failed"] == 1
    assert [f["condition_id"] for f in report["failed"]] == [broken]
    selection = select_steps(labels_path, 5, CoverageGrid.of_pool(pool, 2), seed=0,
                             unstable_causes=CAUSES)
    assert broken not in selection.condition_ids.tolist()
    write_steps(labels_path, selection, tmp_path / "steps.parquet")
    steps = pq.read_table(tmp_path / "steps.parquet")
    assert broken not in steps["condition_id"].to_pylist()
    assert np.all(steps["label"].is_valid().to_numpy(zero_copy_only=False))


def test_the_holdout_stage_labels_continuous_states_no_training_table_holds(
        reference: tuple[Path, str]) -> None:
    """``dvc repro holdout`` (the tiny profile's handful): the held-out rows are keyed by
    ``holdout_id``, as many are decided as the profile asks, and none of their states is in
    the pool, the labels, the balanced steps or the library (checked on the states); a
    second run has nothing to do."""
    workspace, _ = reference
    run([DVC, "repro", "holdout"], workspace)
    params = load_params(workspace / "params.yaml")
    table = pq.read_table(workspace / "data" / "holdout.parquet")
    assert table.column_names[0] == HOLDOUT_ID and "condition_id" not in table.column_names
    assert table[HOLDOUT_ID].to_pylist() == list(range(len(table)))
    status = table["status"].to_pylist()
    assert len(status) - status.count("failed") == params.active_profile.n_holdout > 0
    states = table_states(table)
    for name in ("conditions", "labels", "steps", "psv_library"):
        other = table_states(pq.read_table(workspace / "data" / f"{name}.parquet"))
        assert not shared_states(states, other).any(), name
    report = json.loads((workspace / "reports" / "dataset" / "holdout.json").read_text())
    assert report["in_training_tables"] == {"pool": 0}
    assert report["counts"]["stable"] + report["counts"]["unstable"] == len(status) - status.count(
        "failed")
    assert "Running stage" not in run([DVC, "repro", "holdout"], workspace).stdout


def test_a_held_out_state_that_keeps_failing_is_replaced_by_the_next_one(
        reference: tuple[Path, str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    workspace, _ = reference
    params = load_params(workspace / "params.yaml")
    dataset = params.dataset
    draw = sample_holdout_states(8, dataset.grid, dataset.filters, params.psv, build_model(),
                                 dataset.seed)
    monkeypatch.delenv("DASK_SCHEDULER_ADDRESS", raising=False)
    monkeypatch.setenv(FAULTS_ENV, "always=1")
    monkeypatch.setenv(FAULT_DIR_ENV, str(tmp_path))
    output = tmp_path / "holdout.parquet"
    run_counts = label_holdout(draw.states, 3, params.psv, dataset.grid,
                               ComputeParams(n_workers=2, retries=0, shard_size=1),
                               tmp_path / "holdout", output, "a sampler", progress=False,
                               library_path=workspace / "data" / "psv_library.parquet")
    rows = pq.read_table(output).to_pylist()
    assert [r[HOLDOUT_ID] for r in rows] == [0, 1, 2, 3]
    assert [r["status"] == "failed" for r in rows] == [False, True, False, False]
    assert run_counts["n_failed"] == 1 and run_counts["n_labelled"] == 4
    stage_rows = {r[HOLDOUT_ID]: r for r in
                  pq.read_table(workspace / "data" / "holdout.parquet").to_pylist()}
    for row in (rows[0], rows[2]):  # the same state, settings and library: the same row
        assert row == stage_rows[row[HOLDOUT_ID]]
