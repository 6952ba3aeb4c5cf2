"""Fault injection for the tests of a task's retries and failure rows, through the
environment (it reaches the Dask worker processes).

``STEP_VIABILITY_FAULTS="once=3,17;always=5"`` makes a task that calls :func:`inject_fault`
(the labelling task does, before any solve) raise :class:`InjectedFaultError` for conditions
3 and 17 on their first attempt and for condition 5 on every attempt. Attempts are counted
across worker processes with one file per attempt (``<condition_id>-<n>``) in
``STEP_VIABILITY_FAULT_DIR``, which must be set with it. The variables are read at each
call; unset, the task is untouched.
"""

from __future__ import annotations

import itertools
import os
from pathlib import Path

FAULTS_ENV = "STEP_VIABILITY_FAULTS"
FAULT_DIR_ENV = "STEP_VIABILITY_FAULT_DIR"


class InjectedFaultError(RuntimeError):
    """The error of a fault injected through ``STEP_VIABILITY_FAULTS``."""


def parse_faults(spec: str) -> dict[str, frozenset[int]]:
    """``"once=3,17;always=5"`` -> ``{"once": {3, 17}, "always": {5}}``."""
    faults = {"once": frozenset(), "always": frozenset()}
    for part in filter(None, (p.strip() for p in spec.split(";"))):
        kind, _, ids = part.partition("=")
        if kind not in faults:
            raise ValueError(f"{FAULTS_ENV}: unknown fault kind {kind!r} (once, always)")
        faults[kind] = frozenset(int(i) for i in ids.split(",") if i.strip())
    return faults


def record_attempt(directory: Path, condition_id: int) -> int:
    """Create the next attempt file ``<condition_id>-<n>`` in ``directory``; return ``n``."""
    for number in itertools.count(1):
        try:
            (directory / f"{condition_id}-{number}").open("x").close()
        except FileExistsError:
            continue
        return number
    raise AssertionError("unreachable")


def inject_fault(condition_id: int) -> None:
    """Raise :class:`InjectedFaultError` when ``STEP_VIABILITY_FAULTS`` asks for a fault on
    this attempt of ``condition_id`` (see the module docstring); no-op when it is unset."""
    spec = os.environ.get(FAULTS_ENV)
    if not spec:
        return
    faults = parse_faults(spec)
    if condition_id not in faults["once"] | faults["always"]:
        return
    directory = os.environ.get(FAULT_DIR_ENV)
    if not directory:
        raise RuntimeError(f"{FAULTS_ENV} needs {FAULT_DIR_ENV} (the attempt records)")
    attempt = record_attempt(Path(directory), condition_id)
    if condition_id in faults["always"] or attempt == 1:
        raise InjectedFaultError(f"injected fault, condition {condition_id}, attempt {attempt}")
