"""Where the MLflow store lives: a SQLite file at the repository root.

The repository root is ``DVC_ROOT`` when DVC sets it (a queued ``dvc exp run`` executes in
``.dvc/tmp/exps/...`` but must log to the real repository), else the directory holding
``dvc.yaml`` found upward from the working directory. The store is created, and the
project's experiment with it, by one process at a time (:func:`store_lock`): several
processes migrating a fresh SQLite store at once fail with ``duplicate column name``.
"""

from __future__ import annotations

import fcntl
import os
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from mlflow import MlflowClient

EXPERIMENT_NAME = "step-viability"
# the experiment kind of the MLflow UI (docs/tracking.md)
EXPERIMENT_KIND_TAG = "mlflow.experimentKind"
EXPERIMENT_KIND = "custom_model_development"
STORE_FILE_NAME = "mlflow.db"
ARTIFACT_DIR_NAME = "mlartifacts"
LOCK_FILE_NAME = ".store.lock"
# The tracking URI relative to the repository root (valid when run from the root).
RELATIVE_TRACKING_URI = f"sqlite:///{STORE_FILE_NAME}"
DVC_ROOT_ENV = "DVC_ROOT"
PIPELINE_FILE_NAME = "dvc.yaml"


def workspace_root(start: Path | None = None) -> Path:
    """The nearest directory holding ``dvc.yaml``, from ``start`` (default: the working
    directory) upward. It holds this execution's ``params.yaml`` and stage outputs."""
    here = (start or Path.cwd()).resolve()
    for directory in (here, *here.parents):
        if (directory / PIPELINE_FILE_NAME).is_file():
            return directory
    raise FileNotFoundError(f"no {PIPELINE_FILE_NAME} in {here} or any parent directory")


def repository_root(start: Path | None = None) -> Path:
    """The repository whose store every run logs to: ``DVC_ROOT`` if set, else
    :func:`workspace_root`. Always absolute."""
    dvc_root = os.environ.get(DVC_ROOT_ENV)
    return Path(dvc_root).resolve() if dvc_root else workspace_root(start)


def tracking_uri(root: Path | None = None) -> str:
    """``sqlite:///<absolute root>/mlflow.db`` for ``root`` (default: :func:`repository_root`)."""
    return f"sqlite:///{(root or repository_root()).resolve() / STORE_FILE_NAME}"


def artifact_location(root: Path) -> str:
    """The ``file://`` URI of the artifact directory ``<root>/mlartifacts``."""
    return (root.resolve() / ARTIFACT_DIR_NAME).as_uri()


@contextmanager
def store_lock(root: Path) -> Iterator[None]:
    """Hold an exclusive inter-process lock for the store of ``root``.

    The lock file is ``<root>/mlartifacts/.store.lock`` (git-ignored with the artifacts),
    not the database: opening and closing the SQLite file itself would drop SQLite's own
    locks.
    """
    artifact_dir = root.resolve() / ARTIFACT_DIR_NAME
    artifact_dir.mkdir(parents=True, exist_ok=True)
    with open(artifact_dir / LOCK_FILE_NAME, "w") as lock_file:
        fcntl.flock(lock_file, fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(lock_file, fcntl.LOCK_UN)


def ensure_experiment(client: MlflowClient, root: Path) -> str:
    """The id of the project's experiment, created (with its artifacts under
    ``<root>/mlartifacts``) if needed, and tagged ``mlflow.experimentKind:
    custom_model_development`` (the UI's experiment kind when its GenAI / Model training
    toggle is off; with the toggle, the URL parameter ``workflowType=machine_learning``
    decides: docs/tracking.md). Call it, and create ``client`` (its constructor
    creates a missing store), under :func:`store_lock`."""
    experiment = client.get_experiment_by_name(EXPERIMENT_NAME)
    if experiment is None:
        return client.create_experiment(EXPERIMENT_NAME, artifact_location=artifact_location(root),
                                        tags={EXPERIMENT_KIND_TAG: EXPERIMENT_KIND})
    if experiment.tags.get(EXPERIMENT_KIND_TAG) != EXPERIMENT_KIND:  # a store made before
        client.set_experiment_tag(experiment.experiment_id, EXPERIMENT_KIND_TAG, EXPERIMENT_KIND)
    return experiment.experiment_id
