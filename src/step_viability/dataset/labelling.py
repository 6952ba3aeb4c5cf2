"""The labelling task: one grid condition in, one step-table row out (runs on Dask workers).

A row (``dataset.schema.RESULT_SCHEMA``) holds the condition id, the initial state S1
(``S1_Q1`` … ``S1_dQ5``), the PSV outcome (status, label, reason, and the certificate figures:
cause, margin, capture-point distances, the fall slack of each step, each step's constraint
violation without slacks,
re-simulation error, cost, durations, IPOPT status, iterations of every attempt, attempts, the
attempt that found the certificate, wall time) and, for converged plans, the 1 kHz channels of
step 1 as list<double> columns named as in the paper (``Q3``, ``CoM_y``, ``PSW_x``, …).
Everything is deterministic except ``wall_time_s``; see ``docs/dataset.md`` for the schema.
The task honours the test-only fault injection of ``compute.faults``.
"""

from __future__ import annotations

import functools
from pathlib import Path
from typing import Any

import numpy as np

from step_viability.compute.executor import condition_id_of
from step_viability.compute.faults import inject_fault
from step_viability.dataset.schema import (
    INITIAL_STATE_COLUMNS,
    LIBRARY_SCHEMA,
    OUTCOME_FIELDS,
    RESULT_SCHEMA,
)
from step_viability.psv.library import PlanLibrary, library_digest, warm_starts_of
from step_viability.psv.params import PSVParams
from step_viability.psv.search import label_state, library_plan
from step_viability.psv.trajectory import planned_channels
from step_viability.robot.model import build_model


@functools.lru_cache(maxsize=2)
def _settings(settings_json: str) -> PSVParams:
    return PSVParams.model_validate_json(settings_json)


def load_library(settings: PSVParams, path: Path) -> PlanLibrary | None:
    """The plan library of the search of ``settings`` from a ``LIBRARY_SCHEMA`` file
    (:func:`~step_viability.psv.library.warm_starts_of` of its rows)."""
    import pyarrow.parquet as pq

    try:
        table = pq.read_table(path)
    except FileNotFoundError:
        raise FileNotFoundError(
            f"psv.warm_start_library is set but the library {path} does not exist here: "
            "run `dvc repro library` first (on a cluster, give the workers the project "
            "directory), or set it to null") from None
    states = np.column_stack([table[name].to_numpy() for name in INITIAL_STATE_COLUMNS])
    return warm_starts_of(settings, states, table["status"].to_pylist(),
                          [None if plan is None else np.asarray(plan)
                           for plan in table["plan"].to_pylist()])


def library_reference(settings: PSVParams, path: Path) -> tuple[str, str] | None:
    """What the label tasks get to find the library: (path, :func:`library_digest` of its
    content), read and checked here, before any work; None when
    ``psv.warm_start_library`` is not set."""
    starts = load_library(settings, path) if settings.uses_library else None
    return None if starts is None else (str(path), library_digest(starts))


@functools.lru_cache(maxsize=2)
def read_library(path: str, digest: str, settings: PSVParams) -> PlanLibrary:
    """The plan library of ``settings`` at ``path``, once per process,
    checked against the ``digest`` that the label fingerprint names (a worker that sees
    another file there stops)."""
    library = load_library(settings, Path(path))
    if library is None or library_digest(library) != digest:
        raise ValueError(f"the warm-start library {path} is not the one this run was "
                         "fingerprinted with: the workers must see the driver's file")
    return library


def library_for(settings: PSVParams, path: Path) -> PlanLibrary | None:
    """The plan library the search of ``settings`` uses (:func:`library_reference`), or
    None."""
    reference = library_reference(settings, path)
    return None if reference is None else read_library(*reference, settings)


def condition_item(condition_id: int, state: np.ndarray) -> dict[str, Any]:
    """The item a labelling task receives: its id and S1 as plain floats (picklable)."""
    return {"condition_id": int(condition_id),
            **{name: float(v) for name, v in zip(INITIAL_STATE_COLUMNS, state, strict=True)}}


def _base_row(item: dict[str, Any], status: str,
              schema: tuple[str, ...] = RESULT_SCHEMA.names) -> dict[str, Any]:
    row: dict[str, Any] = dict.fromkeys(schema)
    row["condition_id"] = condition_id_of(item)
    row.update({name: float(item[name]) for name in INITIAL_STATE_COLUMNS})
    row["status"] = status
    return row


def _state(item: dict[str, Any]) -> np.ndarray:
    return np.array([item[name] for name in INITIAL_STATE_COLUMNS], dtype=float)


def label_condition(item: dict[str, Any], settings_json: str | None = None,
                    backend: str | None = None,
                    library: tuple[str, str] | None = None) -> dict[str, Any]:
    """Solve PSV for one condition and return its step-table row (``RESULT_SCHEMA``);
    ``library`` = :func:`library_reference` of the warm-start library, if the search uses
    one."""
    inject_fault(condition_id_of(item))
    settings = _settings(settings_json or PSVParams().model_dump_json())
    outcome = label_state(settings, _state(item), backend,
                          None if library is None else read_library(*library, settings))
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


def library_condition(item: dict[str, Any], settings_json: str,
                      backend: str | None = None) -> dict[str, Any]:
    """One library state: its cold-search outcome and the plan a library keeps of it
    (:func:`~step_viability.psv.search.library_plan`; ``LIBRARY_SCHEMA``)."""
    inject_fault(condition_id_of(item))
    outcome, plan = library_plan(_settings(settings_json), _state(item), backend)
    row = _base_row(item, outcome.status, LIBRARY_SCHEMA.names)
    row["plan"] = None if plan is None else plan.tolist()
    return row


def failure_row(item: dict[str, Any], error_text: str,
                schema: tuple[str, ...] = RESULT_SCHEMA.names) -> dict[str, Any]:
    """The row of a task that kept raising: status ``failed``, the error kept."""
    row = _base_row(item, "failed", schema)
    row["error"] = error_text
    return row


def library_failure_row(item: dict[str, Any], error_text: str) -> dict[str, Any]:
    """:func:`failure_row` of a library state (``LIBRARY_SCHEMA``)."""
    return failure_row(item, error_text, LIBRARY_SCHEMA.names)
