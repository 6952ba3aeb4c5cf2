"""MLflow tracking for the pipeline (see ``docs/tracking.md``): the SQLite store at the
repository root, a parent run per pipeline execution, a child run per stage, nested runs
below, and the run-id record each stage leaves as a DVC output."""

from step_viability.tracking.runs import (
    RunRecord,
    child_run,
    flatten,
    log_figure_artifact,
    log_json_artifact,
    log_metrics,
    log_params,
    pipeline_key,
    run_record_path,
    stage_run,
)
from step_viability.tracking.store import (
    EXPERIMENT_NAME,
    repository_root,
    tracking_uri,
    workspace_root,
)

__all__ = [
    "EXPERIMENT_NAME",
    "RunRecord",
    "child_run",
    "flatten",
    "log_figure_artifact",
    "log_json_artifact",
    "log_metrics",
    "log_params",
    "pipeline_key",
    "repository_root",
    "run_record_path",
    "stage_run",
    "tracking_uri",
    "workspace_root",
]
