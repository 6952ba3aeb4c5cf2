"""The champion in the MLflow registry: the pyfunc logged as models-from-code, one version
per distinct artifact, the alias pointing at it, and its tags.

A version is identified by ``artifact_digest`` (``serving.artifact.artifact_digest``: the
artifact files and the source the model carries) and its ``profile``: registering an
artifact that already has a version on that profile moves the alias to it and rewrites its
tags (the latency profile is measured again) and description instead of creating a new
version, so rerunning the register stage on unchanged inputs adds no version. A DVC
experiment (``DVC_EXP_NAME`` set) registers a new artifact as a version tagged with the
experiment and the params it changed, and neither moves the alias nor touches an existing
version; ``python -m step_viability.serving.promote``
moves the alias explicitly. Every version is tagged with the ``profile`` it was trained on; a
profile other than the default one points its own alias, ``<alias>-<profile>`` (e.g.
``champion-paper``), so a paper run never moves the quick profile's alias. Model-version
metrics are empty with a SQLite store, so the latency profile lives in the version's tags
(``latency.<key>``), its description and a JSON artifact of the run.
"""

from __future__ import annotations

import re
import shutil
import sys
import tempfile
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from importlib.metadata import version as installed_version
from pathlib import Path
from typing import Any

import mlflow
import pandas as pd
from mlflow import MlflowClient
from mlflow.entities.model_registry import ModelVersion
from mlflow.exceptions import MlflowException
from mlflow.models import ModelSignature
from mlflow.types import DataType
from mlflow.types.schema import ColSpec, ParamSchema, ParamSpec, Schema

import step_viability
from step_viability.paths import DEFAULT_PROFILE
from step_viability.serving.artifact import CHAMPION_ARTIFACT, served_files
from step_viability.tracking.git import params_changed_since_commit
from step_viability.tracking.runs import EXPERIMENT_NAME_TAG

DIGEST_TAG = "artifact_digest"
PROFILE_TAG = "profile"
LATENCY_TAG_PREFIX = "latency."
# The models-from-code file; not imported here (it calls mlflow.models.set_model).
PYFUNC_FILE = Path(__file__).with_name("pyfunc_model.py")
SERVED_PACKAGES = ("mlflow", "numba", "numpy", "pandas", "pydantic", "scikit-learn", "skops")


def profile_alias(alias: str, profile: str) -> str:
    """The alias a registration on ``profile`` points: ``alias`` for the default profile
    (``paths.DEFAULT_PROFILE``), ``<alias>-<profile>`` for any other."""
    return alias if profile == DEFAULT_PROFILE else f"{alias}-{profile}"


def model_uri(name: str, *, alias: str | None = None, version: int | str | None = None) -> str:
    """The registry URI of a model version: ``models:/<name>@<alias>`` by its alias, else
    ``models:/<name>/<version>`` by its number."""
    if (alias is None) == (version is None):
        raise ValueError("model_uri needs exactly one of alias and version")
    return f"models:/{name}@{alias}" if alias is not None else f"models:/{name}/{version}"


def describe_registry(client: MlflowClient, name: str) -> str:
    """One sentence on what the store holds of ``name``: its aliases and versions (for an
    error about a missing alias or version), or that it has no such model."""
    try:
        found = client.get_registered_model(name)
    except MlflowException:
        return (f"this store has no registered model {name!r} (dvc repro registers one, "
                f"dvc repro -f register into a new store)")
    aliases = ", ".join(f"@{alias} (version {version})"
                        for alias, version in sorted(found.aliases.items())) or "none"
    versions = sorted(int(v.version) for v in client.search_model_versions(f"name = '{name}'"))
    shown = ", ".join(map(str, versions)) or "none"
    return (f"this store's aliases of {name}: {aliases}; versions: {shown} (each profile has "
            f"its own alias: @champion for quick, @champion-<profile> for the others)")


_MODEL_URI = re.compile(r"^models:/(?P<name>[^/@]+)(?:@(?P<alias>[^/]+)|/(?P<version>[^/]+))/?$")


def missing_model(client: MlflowClient, uri: str) -> str | None:
    """For a registry URI (``models:/<name>@<alias>`` or ``models:/<name>/<version>``) that
    this store cannot resolve, one line saying so and naming what the store has
    (:func:`describe_registry`); None for a URI it resolves, or any other URI."""
    match = _MODEL_URI.match(uri)
    if match is None:
        return None
    name, alias, version = match["name"], match["alias"], match["version"]
    try:
        if alias is not None:
            client.get_model_version_by_alias(name, alias)
        elif version != "latest":
            client.get_model_version(name, version)
        elif not client.search_model_versions(f"name = '{name}'"):
            raise MlflowException(f"no version of {name}")
    except MlflowException:
        what = f"alias @{alias}" if alias is not None else f"version {version}"
        return f"{uri}: no {what} in this store; {describe_registry(client, name)}"
    return None


def signature() -> ModelSignature:
    """Outputs ``p_stable``, ``stable``, ``in_domain``, ``domain`` (``serving.domain``) and
    ``visible_fall`` (``serving.falls``), and one param, ``threshold`` (a double, default
    null: the registered operating point), which the model validates (finite, in [0, 1]).

    No input schema: it would make MLflow drop extra columns before the model sees them (and
    coerce some types), so the model could not reject a request with an unexpected series;
    the input is described by the input example, the ``input_series`` metadata and
    docs/serving.md, and validated by the model. Without a params schema MLflow would drop
    every param before the model sees it (with a warning), so a request's ``threshold``
    would be ignored; undeclared params are still dropped by MLflow (the guard of
    ``serving.serve`` answers them with 400)."""
    return ModelSignature(outputs=Schema([ColSpec(DataType.double, "p_stable"),
                                          ColSpec(DataType.boolean, "stable"),
                                          ColSpec(DataType.boolean, "in_domain"),
                                          ColSpec(DataType.string, "domain"),
                                          ColSpec(DataType.string, "visible_fall")]),
                          params=ParamSchema([ParamSpec("threshold", DataType.double, None)]))


@contextmanager
def python_path_kept() -> Iterator[None]:
    """``sys.path`` as it was, on exit. MLflow puts a model's code directory first on
    ``sys.path`` when it loads the model (``log_model`` does too, to check the input example)
    and leaves it there; the served model carries only part of ``step_viability``, so a
    module imported later in this process, or a Dask worker spawned later (it starts with
    this process's ``sys.path``), would find that partial copy instead of the package."""
    saved = list(sys.path)
    try:
        yield
    finally:
        sys.path[:] = saved


def load_served_model(uri: str) -> mlflow.pyfunc.PyFuncModel:
    """The pyfunc at ``uri``, loaded without leaving its code directory on ``sys.path``
    (:func:`python_path_kept`)."""
    with python_path_kept():
        return mlflow.pyfunc.load_model(uri)


def log_served_model(artifact_dir: Path, series: Sequence[str],
                     input_example: pd.DataFrame) -> mlflow.models.model.ModelInfo:
    """Log the pyfunc in the active run: the package files of ``SERVED_SOURCES`` (nothing
    else: the model does not need the solver or the modeling stack), the artifact
    directory, the signature, an input example (one step), the input series as metadata
    and pinned requirements (no inference by re-import)."""
    package = Path(step_viability.__file__).parent
    with tempfile.TemporaryDirectory() as staging:
        code = Path(staging) / package.name
        for path in served_files():
            target = code / path.relative_to(package)
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(path, target)
        with python_path_kept():
            return mlflow.pyfunc.log_model(
                name="model", python_model=str(PYFUNC_FILE),
                artifacts={CHAMPION_ARTIFACT: str(artifact_dir)},
                code_paths=[str(code)], signature=signature(), input_example=input_example,
                metadata={"input_series": list(series), "sample_rate_hz": 1000},
                pip_requirements=[f"{p}=={installed_version(p)}" for p in SERVED_PACKAGES])


def version_with_digest(client: MlflowClient, name: str, digest: str,
                        profile: str) -> ModelVersion | None:
    """The version of ``name`` registered for ``digest`` on ``profile``, if any (a version
    without a profile tag predates the tag and belongs to the default profile's alias)."""
    if client.search_registered_models(filter_string=f"name = '{name}'") == []:
        return None
    for version in client.search_model_versions(f"name = '{name}'"):
        if version.tags.get(DIGEST_TAG) == digest and \
                version.tags.get(PROFILE_TAG, profile) == profile:
            return version
    return None


def latency_tags(profile: Mapping[str, Any]) -> dict[str, str]:
    return {f"{LATENCY_TAG_PREFIX}{key}": f"{value:.6g}" if isinstance(value, float) else str(value)
            for key, value in profile.items()}


def register_version(client: MlflowClient, model_uri: str, name: str,
                     tags: Mapping[str, str]) -> ModelVersion:
    """A new version of ``name`` (created if needed) from ``model_uri`` with ``tags``.
    ``mlflow.register_model`` creates the model itself, so that its one line says what
    happened ("Successfully registered model" in a new store, "already exists" after)."""
    new = client.search_registered_models(filter_string=f"name = '{name}'") == []
    version = mlflow.register_model(model_uri, name, tags=dict(tags))
    if new:
        client.update_registered_model(name, description="Predicted step viability from the "
                                       "planned step's series (step-viability project)")
    return version


def refresh_version(client: MlflowClient, version: ModelVersion, alias: str | None,
                    tags: Mapping[str, str], description: str) -> ModelVersion:
    """Set the tags and description of ``version`` and point ``alias`` at it (no alias: an
    experiment's version, which leaves the alias where it is)."""
    for key, value in tags.items():
        client.set_model_version_tag(version.name, version.version, key, value)
    client.update_model_version(version.name, version.version, description=description)
    if alias is not None:
        client.set_registered_model_alias(version.name, alias, version.version)
    return client.get_model_version(version.name, version.version)


def record_registration(client: MlflowClient, version: ModelVersion, *, new: bool, alias: str,
                        experiment: str | None, tags: Mapping[str, str],
                        description: Callable[[Mapping[str, str]], str],
                        workspace: Path) -> tuple[ModelVersion, str | None]:
    """When the alias moves. Outside a DVC experiment (``experiment`` is None) ``version``
    gets ``tags`` and ``description(tags)`` and ``alias`` points at it, new or not. In an
    experiment the alias stays where it is: a ``new`` version (the experiment's own
    artifact) is tagged ``dvc_exp_name`` and ``params_changed`` (the keys of params.yaml
    the experiment changed in ``workspace``) as well; a version registered earlier is left
    as it is. Returns the version and the alias that now points at it (None in an
    experiment)."""
    if experiment is None:
        return refresh_version(client, version, alias, tags, description(tags)), alias
    if new:
        tags = {**tags, EXPERIMENT_NAME_TAG: experiment,
                "params_changed": ",".join(params_changed_since_commit(workspace))}
        return refresh_version(client, version, None, tags, description(tags)), None
    return version, None


def describe_version(candidate: str, provenance: Mapping[str, str],
                     point: Mapping[str, float],
                     profile: Mapping[str, Any]) -> str:
    """The version's description: rule, features, operating point, latency, provenance."""
    return "\n".join([
        f"Champion `{candidate}`, chosen by rule `{provenance['selection_rule']}`.",
        f"Features: {provenance['features']} (series {provenance['sensors']}).",
        f"Operating point: stable iff p_stable > {point['threshold']:.4g}; out-of-fold "
        f"specificity {point['specificity']:.4f}, recall {point['recall']:.4f}, ROC AUC "
        f"{point['roc_auc']:.4f}.",
        f"Latency, one step from raw series to P(stable), in process: classifier "
        f"(validation, features, compiled forest) p50 {profile['p50_ms']:.4f} ms, p95 "
        f"{profile['p95_ms']:.4f} ms, p99 {profile['p99_ms']:.4f} ms; the loaded pyfunc on a "
        f"one-row DataFrame p50 {profile['pyfunc_p50_ms']:.4f} ms, p99 "
        f"{profile['pyfunc_p99_ms']:.4f} ms; batch {profile['batch_steps_per_s']:.0f} "
        f"steps/s; forest {profile['forest_skops_bytes']} bytes (skops).",
        f"Dataset sha256 {provenance['dataset_sha256'][:16]}…, params sha256 "
        f"{provenance['params_sha256'][:16]}…, git {provenance['git_commit'][:12]}."])
