"""The label fingerprint of the labeller that the settings and files describe now
(:func:`labeller_fingerprint`): the one the label stage would give its shards, so a
label-quality benchmark records which labeller it measured (its JSON's
``label_fingerprint``) and the report can tell whether that is the current one."""

from __future__ import annotations

from pathlib import Path

from step_viability.dataset.grid import GridParams
from step_viability.dataset.label_run import label_fingerprint
from step_viability.dataset.labelling import library_reference
from step_viability.psv.backend import resolve_backend
from step_viability.psv.params import PSVParams

FINGERPRINT_KEY = "label_fingerprint"


def labeller_fingerprint(psv: PSVParams, grid: GridParams, library_path: Path) -> str:
    """:func:`~step_viability.dataset.label_run.label_fingerprint` of ``psv`` and ``grid``
    with this process's PSV backend (``resolve_backend``: ``$STEP_VIABILITY_PSV_BACKEND``,
    else ``compiled`` when a C compiler is found), ``$STEP_VIABILITY_CFLAGS`` and, when
    ``psv.warm_start_library`` is set, the content digest of the library file at
    ``library_path`` (``PathTable.plan_library``; read and checked as the label stage
    does): the solver settings, the grid, the source of the labelling code and the
    library, as ``label_pool`` computes it."""
    reference = library_reference(psv, library_path)
    return label_fingerprint(psv, grid, resolve_backend(),
                             None if reference is None else reference[1])
