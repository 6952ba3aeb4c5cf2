"""Fitted scikit-learn models as files: skops (no pickle), byte-reproducible.

A light module (skops and the standard library only): the served model imports it.
"""

from __future__ import annotations

import io
import re
import zipfile
from pathlib import Path
from typing import Any

# skops refuses to load types it does not know are safe; a forest needs its tree class.
SKOPS_TRUSTED_TYPES = ("sklearn.tree._tree.Tree",)


# skops names the arrays of a file and the ``__id__`` of its nodes after ``id()`` of the
# objects and stamps the zip entries with the time: both vary between runs.
_SKOPS_ID = re.compile(r'("__id__": |"file": ")(\d+)')
_ZIP_EPOCH = (1980, 1, 1, 0, 0, 0)


def canonical_skops(data: bytes) -> bytes:
    """The skops file ``data`` with its object ids renumbered in order of first appearance
    in ``schema.json`` and its entries sorted and stamped 1980-01-01: equal models give equal
    bytes, and the file loads as before."""
    with zipfile.ZipFile(io.BytesIO(data)) as source:
        numbers: dict[str, str] = {}

        def renumber(match: re.Match[str]) -> str:
            return match.group(1) + numbers.setdefault(match.group(2), str(len(numbers)))

        schema = _SKOPS_ID.sub(renumber, source.read("schema.json").decode())
        entries = {"schema.json": schema.encode()}
        for name in source.namelist():
            if name != "schema.json":
                stem, dot, suffix = name.partition(".")
                entries[f"{numbers[stem]}{dot}{suffix}"] = source.read(name)
    buffer = io.BytesIO()
    with zipfile.ZipFile(buffer, "w") as target:
        for name in sorted(entries):
            target.writestr(zipfile.ZipInfo(name, _ZIP_EPOCH), entries[name],
                            compress_type=zipfile.ZIP_DEFLATED)
    return buffer.getvalue()


def save_model(model: Any, path: Path) -> None:
    """Save a fitted scikit-learn model with skops (no pickle), byte-reproducibly
    (:func:`canonical_skops`), atomically."""
    import skops.io

    from step_viability.workspace import write_bytes  # not at load time: keeps loading light

    write_bytes(canonical_skops(skops.io.dumps(model)), path)


def load_model(path: Path) -> Any:
    """Load a model saved by :func:`save_model`, trusting only :data:`SKOPS_TRUSTED_TYPES`
    beyond skops' defaults."""
    import skops.io

    return skops.io.load(path, trusted=list(SKOPS_TRUSTED_TYPES))
