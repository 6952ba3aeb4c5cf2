"""The labelling task: one grid condition in, one step-table row out (runs on Dask workers).

A row holds the condition id, the initial state S1 (``S1_Q1`` … ``S1_dQ5``), the PSV outcome
(status, label, reason, and the certificate figures: margin, capture-point distances, fall
slack, constraint violation without slacks, re-simulation error, cost, durations, IPOPT
status, iterations of every attempt, attempts, the attempt that found the certificate, wall
time) and, for converged plans, the 1 kHz channels of step 1 as
list<double> columns named as in the paper (``Q3``, ``CoM_y``, ``PSW_x``, …). Everything is
deterministic except ``wall_time_s``; see ``docs/dataset.md`` for the schema.

Fault injection (tests only): ``STEP_VIABILITY_FAULTS="once=3,17;always=5"`` makes the task of
condition 3 and 17 raise :class:`InjectedFaultError` on its first attempt and condition 5 on
every attempt, before any solve. Attempts are counted across worker processes with one file
per attempt (``<condition_id>-<n>``) in ``STEP_VIABILITY_FAULT_DIR``, which must be set with
it. The variables are read by the worker at each call; unset, the task is untouched.
"""

from __future__ import annotations

import functools
import itertools
import os
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa

from step_viability.compute.executor import condition_id_of
from step_viability.dataset.grid import STATE_COLUMNS
from step_viability.psv.settings import PSVSettings
from step_viability.psv.solve import label_state
from step_viability.psv.trajectory import CHANNELS, planned_channels
from step_viability.robot.model import build_model

INITIAL_STATE_COLUMNS = tuple(f"S1_{name}" for name in STATE_COLUMNS)
OUTCOME_FIELDS = (
    ("reason", pa.string()),
    ("margin", pa.float64()),
    ("d_cp_S2", pa.float64()),
    ("d_cp_S3", pa.float64()),
    ("violation", pa.float64()),
    ("constraint_violation", pa.float64()),
    ("resimulation_error", pa.float64()),
    ("cost", pa.float64()),
    ("T1", pa.float64()),
    ("T2", pa.float64()),
    ("solver_status", pa.string()),
    ("iterations", pa.int64()),
    ("attempts", pa.int64()),
    ("certificate_attempt", pa.int64()),
    ("wall_time_s", pa.float64()),
)
NONDETERMINISTIC_COLUMNS = ("wall_time_s",)
FAULTS_ENV = "STEP_VIABILITY_FAULTS"
FAULT_DIR_ENV = "STEP_VIABILITY_FAULT_DIR"

RESULT_SCHEMA = pa.schema(
    [
        pa.field("condition_id", pa.int64(), nullable=False),
        *(pa.field(name, pa.float64(), nullable=False) for name in INITIAL_STATE_COLUMNS),
        pa.field("status", pa.string(), nullable=False),
        pa.field("label", pa.int8()),
        *(pa.field(name, kind) for name, kind in OUTCOME_FIELDS),
        pa.field("n_samples", pa.int32()),
        *(pa.field(name, pa.list_(pa.float64())) for name in CHANNELS),
        pa.field("error", pa.string()),
    ]
)


@functools.lru_cache(maxsize=2)
def _settings(settings_json: str) -> PSVSettings:
    return PSVSettings.model_validate_json(settings_json)


def condition_item(condition_id: int, state: np.ndarray) -> dict[str, Any]:
    """The item a labelling task receives: its id and S1 as plain floats (picklable)."""
    return {"condition_id": int(condition_id),
            **{name: float(v) for name, v in zip(INITIAL_STATE_COLUMNS, state, strict=True)}}


def _base_row(item: dict[str, Any], status: str) -> dict[str, Any]:
    row: dict[str, Any] = {"condition_id": condition_id_of(item)}
    row.update({name: float(item[name]) for name in INITIAL_STATE_COLUMNS})
    row.update({"status": status, "label": None, "n_samples": None, "error": None})
    row.update({name: None for name, _ in OUTCOME_FIELDS})
    row.update({name: None for name in CHANNELS})
    return row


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


def label_condition(item: dict[str, Any], settings_json: str | None = None,
                    backend: str | None = None) -> dict[str, Any]:
    """Solve PSV for one condition and return its step-table row (``RESULT_SCHEMA``)."""
    inject_fault(condition_id_of(item))
    settings = _settings(settings_json or PSVSettings().model_dump_json())
    s1 = np.array([item[name] for name in INITIAL_STATE_COLUMNS], dtype=float)
    outcome = label_state(settings, s1, backend)
    row = _base_row(item, outcome.status)
    row["label"] = outcome.label
    record = outcome.record()
    for name, _ in OUTCOME_FIELDS:
        value = record[name]
        row[name] = None if isinstance(value, float) and np.isnan(value) else value
    if outcome.solution is not None:
        channels = planned_channels(build_model(), outcome.solution)
        row["n_samples"] = len(channels["Q1"])
        row.update({name: values.tolist() for name, values in channels.items()})
    return row


def failure_row(item: dict[str, Any], error_text: str) -> dict[str, Any]:
    """The row of a task that kept raising: status ``failed``, the error kept."""
    row = _base_row(item, "failed")
    row["error"] = error_text
    return row
