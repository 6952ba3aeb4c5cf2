"""SHA-256 of a file, and of a set of files, each labelled (standard library only: the served
model uses it).

The digest is that of ``label₁ \\0 bytes₁ \\0 label₂ \\0 bytes₂ \\0 …`` in the given order, so
renaming, editing, adding or removing a file changes it.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable
from pathlib import Path


def files_sha256(labelled: Iterable[tuple[str, Path]]) -> str:
    """The hex digest of the module docstring over ``(label, path)`` pairs."""
    digest = hashlib.sha256()
    for label, path in labelled:
        digest.update(label.encode() + b"\0" + path.read_bytes() + b"\0")
    return digest.hexdigest()


def file_sha256(path: Path) -> str:
    """The hex SHA-256 of one file's bytes (what ``sha256sum`` prints)."""
    return hashlib.sha256(path.read_bytes()).hexdigest()
