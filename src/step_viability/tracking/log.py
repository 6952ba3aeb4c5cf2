"""What a stage logs to its active MLflow run: nested params and metrics as dotted keys
(:func:`flatten`, :func:`log_params`, :func:`log_metrics`), JSON and figure artifacts, and
what the process used (:func:`process_resources`). Only the driver logs: never call these
from Dask workers."""

from __future__ import annotations

import resource
import time
from collections.abc import Mapping
from numbers import Real
from typing import Any

import mlflow
import psutil
from pydantic import BaseModel

from step_viability.workspace import json_text


def flatten(mapping: Mapping[str, Any] | BaseModel, prefix: str = "") -> dict[str, Any]:
    """``{"a": {"b": 1}}`` -> ``{"a.b": 1}``: nested params or metrics as MLflow keys.
    Pydantic models (params.yaml sections) count as mappings, at any level."""
    if isinstance(mapping, BaseModel):
        mapping = mapping.model_dump(mode="json")
    flat: dict[str, Any] = {}
    for key, value in mapping.items():
        name = f"{prefix}{key}"
        if isinstance(value, Mapping | BaseModel):
            flat.update(flatten(value, prefix=f"{name}."))
        else:
            flat[name] = value
    return flat


def log_params(params: Mapping[str, Any] | BaseModel) -> None:
    """Log (nested) parameters, mappings or pydantic models such as params.yaml sections,
    to the active run as dotted keys."""
    flat = flatten(params)
    if flat:
        mlflow.log_params(flat)


def log_metrics(metrics: Mapping[str, Any], step: int | None = None) -> None:
    """Log (nested) numeric metrics to the active run as dotted keys; booleans count as
    0/1, numpy scalars are accepted; anything else raises ``TypeError``."""
    values: dict[str, float] = {}
    for name, value in flatten(metrics).items():
        if not isinstance(value, Real):
            raise TypeError(f"metric {name!r} is not a number: {value!r}")
        values[name] = float(value)
    if values:
        mlflow.log_metrics(values, step=step)


def log_json_artifact(data: Any, artifact_file: str) -> None:
    """Log ``data`` to the active run as a sorted, indented JSON artifact (numpy values and
    paths are converted)."""
    mlflow.log_text(json_text(data), artifact_file)


def log_figure_artifact(figure: Any, artifact_file: str, dpi: int = 150) -> None:
    """Log a matplotlib figure to the active run as an image artifact (PNG for ``.png``)."""
    mlflow.log_figure(figure, artifact_file, save_kwargs={"dpi": dpi, "bbox_inches": "tight"})


def process_resources() -> dict[str, float]:
    """What this process has used so far: ``wall_s`` since it started (imports included),
    ``cpu_s``, the CPU time (user + system) of its threads, of its ended children and of the
    children still running (joblib's workers, say), so ``cpu_s / wall_s`` is the number of
    cores kept busy on average; ``peak_rss_mb``, its own peak resident memory, and
    ``peak_child_rss_mb``, the largest peak of a child process that has ended (a Dask worker
    of a closed LocalCluster, say; 0 without one). Children running at the same time are not
    summed: this is a per-process peak, not the stage's total."""
    usage = {who: resource.getrusage(who) for who in (resource.RUSAGE_SELF,
                                                      resource.RUSAGE_CHILDREN)}
    cpu = sum(u.ru_utime + u.ru_stime for u in usage.values())
    for child in psutil.Process().children(recursive=True):
        try:
            times = child.cpu_times()
        except psutil.Error:  # ended meanwhile: counted in RUSAGE_CHILDREN once reaped
            continue
        cpu += times.user + times.system
    return {"wall_s": time.time() - psutil.Process().create_time(),
            "cpu_s": cpu,
            "peak_rss_mb": usage[resource.RUSAGE_SELF].ru_maxrss / 1024,  # KiB on Linux
            "peak_child_rss_mb": usage[resource.RUSAGE_CHILDREN].ru_maxrss / 1024}
