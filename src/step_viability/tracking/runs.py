"""Runs: one parent per pipeline execution, one child per stage, nested children below.

Each DVC stage is its own process, so a stage finds the parent of its pipeline execution
by the tag ``pipeline_key`` (a hash of the git commit, ``DVC_EXP_NAME`` and the content of
``params.yaml``) or creates it. :func:`stage_run` opens the stage's run under it and writes
the run-id record ``reports/runs/<stage>.json``, a DVC output, so a stage restored from
DVC's run cache still points at the run that produced it. What a run logs is
:mod:`step_viability.tracking.log`; what git says about the workspace,
:mod:`step_viability.tracking.git`. Only the driver logs: never call these from Dask
workers.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import mlflow
import yaml
from mlflow import MlflowClient
from pydantic import BaseModel

from step_viability.tracking.git import PARAMS_FILE_NAME, git_commit, source_is_dirty
from step_viability.tracking.log import log_metrics, log_params, process_resources
from step_viability.tracking.store import (
    EXPERIMENT_NAME,
    RELATIVE_TRACKING_URI,
    ensure_experiment,
    repository_root,
    store_lock,
    tracking_uri,
    workspace_root,
)
from step_viability.workspace import write_json

PIPELINE_KEY_TAG = "pipeline_key"
RUN_KIND_TAG = "run_kind"
STAGE_TAG = "stage"
GIT_COMMIT_TAG = "git_commit"
EXPERIMENT_NAME_TAG = "dvc_exp_name"
DVC_EXP_NAME_ENV = "DVC_EXP_NAME"
STAGE_NAME_PATTERN = re.compile(r"[\w@.+-]+")


@dataclass(frozen=True)
class RunRecord:
    """Which MLflow run produced a stage's outputs. ``tracking_uri`` is relative to the
    repository root (``sqlite:///mlflow.db``), so the record is valid in any clone."""

    stage: str
    run_id: str
    parent_run_id: str
    experiment_id: str
    experiment_name: str
    pipeline_key: str
    tracking_uri: str

    def write(self, path: Path) -> None:
        """Write the record as sorted, indented JSON (atomically)."""
        write_json(asdict(self), path)

    @classmethod
    def read(cls, path: Path) -> RunRecord:
        """Read a record written by :meth:`write`."""
        return cls(**json.loads(path.read_text()))


@dataclass(frozen=True)
class PipelineExecution:
    """What identifies one pipeline execution: the git commit, ``DVC_EXP_NAME`` and the
    content of ``params.yaml`` of the workspace; ``dirty`` is recorded with it, not part of
    its identity."""

    git_commit: str | None
    dvc_exp_name: str | None
    params_text: str | None
    dirty: bool = field(default=False, compare=False)

    @classmethod
    def of(cls, workspace: Path) -> PipelineExecution:
        """The execution running in ``workspace``, from git and the environment."""
        params_path = workspace / PARAMS_FILE_NAME
        return cls(git_commit=git_commit(workspace),
                   dvc_exp_name=os.environ.get(DVC_EXP_NAME_ENV),
                   params_text=params_path.read_text() if params_path.is_file() else None,
                   dirty=source_is_dirty(workspace))

    def summary(self) -> dict[str, str]:
        """The parent run's params: ``params_yaml_sha256`` (of params.yaml's text), ``profile``,
        ``families`` (comma-separated keys of ``features.families``) and ``dirty`` (whether
        the code or the pipeline definition differed from the commit, see
        :func:`source_is_dirty`)."""
        params = yaml.safe_load(self.params_text or "") or {}
        families = (params.get("features") or {}).get("families") or {}
        return {"params_yaml_sha256": hashlib.sha256((self.params_text or "").encode()).hexdigest(),
                "profile": str(params.get("profile")), "families": ",".join(families),
                "dirty": str(self.dirty).lower()}

    @property
    def key(self) -> str:
        """A short hash of the three: the ``pipeline_key`` tag."""
        identity = {"git_commit": self.git_commit, "dvc_exp_name": self.dvc_exp_name,
                    "params_text": self.params_text}
        canonical = json.dumps(identity, sort_keys=True)
        return hashlib.sha256(canonical.encode()).hexdigest()[:16]


def pipeline_key(workspace: Path | None = None) -> str:
    """The identity of a pipeline execution in ``workspace``. Stages of one ``dvc repro``
    or ``dvc exp run`` share it; a new commit, experiment or parameter value gives a new
    one."""
    return PipelineExecution.of(workspace or workspace_root()).key


def _find_or_create_parent(
    client: MlflowClient, experiment_id: str, execution: PipelineExecution
) -> str:
    """The id of the live parent run of ``execution``; created (tagged with its key, commit
    and experiment name, with ``params.yaml`` as an artifact) when there is none. Call it
    under the store lock."""
    key = execution.key
    found = client.search_runs(
        [experiment_id],
        filter_string=f"tags.{PIPELINE_KEY_TAG} = '{key}' and tags.{RUN_KIND_TAG} = 'pipeline'",
        order_by=["attributes.start_time ASC"],
        max_results=1,
    )
    if found:
        return found[0].info.run_id
    tags = {PIPELINE_KEY_TAG: key, RUN_KIND_TAG: "pipeline"}
    if execution.git_commit:
        tags[GIT_COMMIT_TAG] = execution.git_commit
    if execution.dvc_exp_name:
        tags[EXPERIMENT_NAME_TAG] = execution.dvc_exp_name
    commit_label = execution.git_commit[:8] if execution.git_commit else "uncommitted"
    label = execution.dvc_exp_name or commit_label
    parent = client.create_run(experiment_id, tags=tags, run_name=f"pipeline {label} {key[:8]}")
    for name, value in execution.summary().items():
        client.log_param(parent.info.run_id, name, value)
    if execution.params_text is not None:
        client.log_text(parent.info.run_id, execution.params_text, PARAMS_FILE_NAME)
    return parent.info.run_id


@contextmanager
def stage_run(
    stage_name: str,
    params: Mapping[str, Any] | BaseModel | None = None,
    tags: Mapping[str, str] | None = None,
    *,
    record_path: Path,
) -> Iterator[mlflow.ActiveRun]:
    """Open the MLflow run of one DVC stage, under its pipeline execution's parent run.

    Creates the store if needed (once, under an inter-process lock), finds or creates the
    parent, points this process's MLflow at the store and the project's experiment, starts
    the stage run (tags ``stage``, ``pipeline_key``, ``run_kind=stage`` and ``tags``), logs
    ``params`` and writes the run-id record to ``record_path`` (``PathTable.run_record`` of the
    stage's profile: a DVC output of the stage). On the way out
    it logs :func:`process_resources` as ``resources.*`` metrics. The run, and the parent,
    end ``FINISHED``, or ``FAILED`` if the block raises. Use one stage run per
    process; log with :func:`log_metrics` and friends, or the ``mlflow`` API, inside.
    """
    if not STAGE_NAME_PATTERN.fullmatch(stage_name):
        raise ValueError(f"stage name {stage_name!r} may only hold letters, digits, _@.+-")
    root = repository_root()
    workspace = workspace_root()
    uri = tracking_uri(root)
    execution = PipelineExecution.of(workspace)
    key = execution.key
    with store_lock(root):
        client = MlflowClient(tracking_uri=uri)  # creates (migrates) a new store
        experiment_id = ensure_experiment(client, root)
        parent_run_id = _find_or_create_parent(client, experiment_id, execution)
        client.update_run(parent_run_id, status="RUNNING")
    mlflow.set_tracking_uri(uri)
    mlflow.set_experiment(experiment_id=experiment_id)
    run_tags = {**(tags or {}), STAGE_TAG: stage_name, PIPELINE_KEY_TAG: key,
                RUN_KIND_TAG: "stage"}
    parent_status = "FAILED"
    try:
        with mlflow.start_run(run_name=stage_name, parent_run_id=parent_run_id,
                              tags=run_tags) as run:
            RunRecord(
                stage=stage_name,
                run_id=run.info.run_id,
                parent_run_id=parent_run_id,
                experiment_id=experiment_id,
                experiment_name=EXPERIMENT_NAME,
                pipeline_key=key,
                tracking_uri=RELATIVE_TRACKING_URI,
            ).write(record_path)
            log_params(params or {})
            try:
                yield run
            finally:  # also for a failed stage: what it used before it failed
                log_metrics({"resources": process_resources()})
        parent_status = "FINISHED"
    finally:
        client.set_terminated(parent_run_id, status=parent_status)


@contextmanager
def child_run(
    name: str,
    params: Mapping[str, Any] | BaseModel | None = None,
    tags: Mapping[str, str] | None = None,
) -> Iterator[mlflow.ActiveRun]:
    """A run nested under the active run (a stage run, or another child): one per family,
    per fold or per trial. It inherits the ``stage`` and ``pipeline_key`` tags, gets
    ``run_kind=child`` and logs ``params``; give sibling children the same param and
    metric names so the MLflow UI can compare them."""
    active = mlflow.active_run()
    if active is None:
        raise RuntimeError("child_run needs an active run: open it inside stage_run")
    inherited = {key: active.data.tags[key] for key in (STAGE_TAG, PIPELINE_KEY_TAG)
                 if key in active.data.tags}
    run_tags = {**(tags or {}), **inherited, RUN_KIND_TAG: "child"}
    with mlflow.start_run(run_name=name, nested=True, tags=run_tags) as run:
        log_params(params or {})
        yield run
