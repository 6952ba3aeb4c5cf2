"""Shared fixtures: a real Dask cluster started with the ``dask scheduler`` / ``dask worker``
commands (the helpers of ``test_compute``), and a throw-away copy of the repository with a
tiny, fast parameter set for end-to-end runs of the dataset stages."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import yaml

from test_compute import dask_cluster, subprocess_environment

REPO_ROOT = Path(__file__).resolve().parents[1]
VENV_BIN = Path(sys.executable).parent

# The tests' parameters: a coarse transcription (6 intervals a step, refined once to 12) and
# a small grid (speeds down to −6 rad/s), so a solve takes about a second and the pool a few
# seconds; steps from 0.15 s, where most states are stable; labels drawn from the border band
# of the CoM vertical velocity, where both classes are found among a handful of conditions.
TINY_OVERRIDES: dict[str, Any] = {
    "psv": {"intervals_per_step": 6, "refinement_intervals": [12], "warm_start_library": 3,
            "step_duration": [0.15, 0.45]},
    "dataset": {"grid": {"max_speed": 6.0}, "label_sampling": {"method": "border",
                                                               "stop_at_n_per_class": False}},
    "compute": {"n_workers": 2, "shard_size": 1, "retries": 1},
    "profiles": {"tiny": {"n_label": 6, "n_per_class": 2, "n_library": 3}},
    "cv": {"n_splits": 2},
    "champion": {"min_samples": 150},
    "profile": "tiny",
}


def merge(base: dict[str, Any], overrides: dict[str, Any]) -> dict[str, Any]:
    """``base`` with ``overrides`` merged in, mapping by mapping."""
    merged = dict(base)
    for key, value in overrides.items():
        if isinstance(value, dict) and isinstance(merged.get(key), dict):
            merged[key] = merge(merged[key], value)
        else:
            merged[key] = value
    return merged


def tiny_params(overrides: dict[str, Any] | None = None) -> dict[str, Any]:
    """The repository's params.yaml with ``TINY_OVERRIDES`` (and ``overrides``) applied."""
    params = yaml.safe_load((REPO_ROOT / "params.yaml").read_text())
    return merge(merge(params, TINY_OVERRIDES), overrides or {})


def make_workspace(directory: Path, params: dict[str, Any]) -> Path:
    """A git repository holding the working tree of this repository (tracked and untracked,
    not ignored files) with ``params`` as params.yaml, committed; without the results of
    this repository's own runs (``dvc.lock``, ``reports/``), so the pipeline starts afresh."""
    files = subprocess.run(["git", "ls-files", "-co", "--exclude-standard", "-z"],
                           cwd=REPO_ROOT, check=True, capture_output=True).stdout
    for name in filter(None, files.decode().split("\0")):
        source = REPO_ROOT / name
        if name == "dvc.lock" or name.startswith("reports/"):
            continue
        if source.is_file():
            (directory / name).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(source, directory / name)
    (directory / "params.yaml").write_text(yaml.safe_dump(params, sort_keys=False))
    git = ["git", "-c", "user.name=tests", "-c", "user.email=tests@example.invalid"]
    for command in (["init", "-q"], ["add", "-A"], ["commit", "-q", "-m", "workspace"]):
        subprocess.run([*git, *command], cwd=directory, check=True, capture_output=True)
    return directory


def stage_environment(**extra: str) -> dict[str, str]:
    """The environment of stage subprocesses: the venv first on PATH (``python`` in
    dvc.yaml), no MLflow/DVC/Dask settings inherited from the caller."""
    clean = {key: value for key, value in subprocess_environment().items()
             if not key.startswith(("MLFLOW_", "DVC_"))}
    return {**clean, "PATH": f"{VENV_BIN}{os.pathsep}{clean.get('PATH', '')}", **extra}


def run_dvc(root: Path, *args: str) -> subprocess.CompletedProcess[str]:
    """``dvc <args>`` in ``root`` (``dvc init`` first when it has no ``.dvc``) with the stage
    environment and this repository's ``src`` importable; fails the test, with the output,
    when the command fails."""
    environment = stage_environment(PYTHONPATH=str(REPO_ROOT / "src"))
    dvc = str(VENV_BIN / "dvc")
    if not (root / ".dvc").is_dir():
        subprocess.run([dvc, "init", "-q"], cwd=root, check=True, env=environment)
    result = subprocess.run([dvc, *args], cwd=root, env=environment, capture_output=True,
                            text=True)
    assert result.returncode == 0, result.stdout + result.stderr
    return result


def ran_stages(result: subprocess.CompletedProcess[str]) -> set[str]:
    """The stages ``dvc repro`` ran (not the ones it restored or skipped)."""
    return set(re.findall(r"Running stage '([^']+)'", result.stdout))


@pytest.fixture(scope="session")
def dask_address(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """A scheduler and two single-threaded workers on 127.0.0.1 (``dask scheduler`` and
    ``dask worker``); yields the address once both workers are connected."""
    with dask_cluster(tmp_path_factory.mktemp("dask-cluster"), subprocess_environment()) as address:
        yield address
