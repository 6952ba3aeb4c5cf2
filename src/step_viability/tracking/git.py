"""What git says about the workspace: the commit checked out (:func:`git_commit`), whether the
code or the pipeline differs from it (:func:`source_is_dirty`), and which params a
``dvc exp run -S`` changed (:func:`params_changed_since_commit`). Without git each answers
as for an empty history; nothing here raises for a missing ``git``."""

from __future__ import annotations

import subprocess
from pathlib import Path

import yaml

from step_viability.tracking.log import flatten

PARAMS_FILE_NAME = "params.yaml"


def git_commit(directory: Path) -> str | None:
    """The commit checked out in ``directory``, or ``None`` (no git, no commit yet)."""
    try:
        result = subprocess.run(["git", "-C", str(directory), "rev-parse", "--verify", "HEAD"],
                                capture_output=True, text=True, check=False)
    except FileNotFoundError:
        return None
    return result.stdout.strip() if result.returncode == 0 else None


def params_changed_since_commit(workspace: Path) -> list[str]:
    """Dotted keys of ``params.yaml`` whose values differ from the committed file (``git show
    HEAD:params.yaml``): what a ``dvc exp run -S …`` changed. Every key when git has no
    committed params."""
    current = flatten(yaml.safe_load((workspace / PARAMS_FILE_NAME).read_text()) or {})
    try:
        result = subprocess.run(["git", "show", f"HEAD:{PARAMS_FILE_NAME}"], cwd=workspace,
                                capture_output=True, text=True, check=False)
    except OSError:
        return sorted(current)
    committed = flatten(yaml.safe_load(result.stdout) or {}) if result.returncode == 0 else {}
    return sorted(k for k in current.keys() | committed.keys()
                  if current.get(k) != committed.get(k))


SOURCE_PATHS = ("src", "stages", "dvc.yaml", "pyproject.toml")


def source_is_dirty(directory: Path) -> bool:
    """Whether a file of ``SOURCE_PATHS`` (the code and the pipeline) differs from the commit
    checked out in ``directory``, or is new and not ignored; False without git. The
    pipeline's own outputs (dvc.lock, reports/) do not count, nor does params.yaml (its hash
    is a param of its own: a ``dvc exp run -S`` is not dirty code)."""
    try:
        result = subprocess.run(["git", "-C", str(directory), "status", "--porcelain",
                                 "--untracked-files=normal", "--", *SOURCE_PATHS],
                                capture_output=True, text=True, check=False)
    except FileNotFoundError:
        return False
    return result.returncode == 0 and bool(result.stdout.strip())
