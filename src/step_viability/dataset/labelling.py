"""The labelling task: one grid condition in, one step-table row out (runs on Dask workers).

A row (``dataset.schema.RESULT_SCHEMA``) holds the condition id, the initial state S1
(``S1_Q1`` … ``S1_dQ5``), the PSV outcome (status, label, reason, and the certificate figures:
margin, capture-point distances, fall slack, constraint violation without slacks,
re-simulation error, cost, durations, IPOPT status, iterations of every attempt, attempts, the
attempt that found the certificate, wall time) and, for converged plans, the 1 kHz channels of
step 1 as list<double> columns named as in the paper (``Q3``, ``CoM_y``, ``PSW_x``, …).
Everything is deterministic except ``wall_time_s``; see ``docs/dataset.md`` for the schema.
The task honours the test-only fault injection of ``compute.faults``.
"""

from __future__ import annotations

import functools
from typing import Any

import numpy as np

from step_viability.compute.executor import condition_id_of
from step_viability.compute.faults import inject_fault
from step_viability.dataset.schema import INITIAL_STATE_COLUMNS, OUTCOME_FIELDS, RESULT_SCHEMA
from step_viability.psv.params import PSVParams
from step_viability.psv.solve import label_state
from step_viability.psv.trajectory import planned_channels
from step_viability.robot.model import build_model


@functools.lru_cache(maxsize=2)
def _settings(settings_json: str) -> PSVParams:
    return PSVParams.model_validate_json(settings_json)


def condition_item(condition_id: int, state: np.ndarray) -> dict[str, Any]:
    """The item a labelling task receives: its id and S1 as plain floats (picklable)."""
    return {"condition_id": int(condition_id),
            **{name: float(v) for name, v in zip(INITIAL_STATE_COLUMNS, state, strict=True)}}


def _base_row(item: dict[str, Any], status: str) -> dict[str, Any]:
    row: dict[str, Any] = dict.fromkeys(RESULT_SCHEMA.names)
    row["condition_id"] = condition_id_of(item)
    row.update({name: float(item[name]) for name in INITIAL_STATE_COLUMNS})
    row["status"] = status
    return row


def label_condition(item: dict[str, Any], settings_json: str | None = None,
                    backend: str | None = None) -> dict[str, Any]:
    """Solve PSV for one condition and return its step-table row (``RESULT_SCHEMA``)."""
    inject_fault(condition_id_of(item))
    settings = _settings(settings_json or PSVParams().model_dump_json())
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
