"""The columns and parquet schemas of the dataset's tables (docs/dataset.md), in one place
that loads without the solver:

- ``POOL_SCHEMA``: the pool of the conditions stage (``data/conditions.parquet``);
- ``RESULT_SCHEMA``: a row of the labelling task (the label stage's shards);
- ``LABELS_SCHEMA`` and ``TIMING_SCHEMA``: the label stage's ``data/labels.parquet`` (no wall
  time, deterministic) and ``data/labels/timing.parquet`` (the wall time);
- ``STEPS_SCHEMA``: the balanced step table ``data/steps.parquet``.

``condition_id`` is the row index of a state in the full grid (``dataset.grid``) and keys
every table; ``label`` is 1 for stable, 0 for unstable.
"""

from __future__ import annotations

import pyarrow as pa

from step_viability.psv.channels import CHANNELS

ID_COLUMN = "condition_id"
LABEL_COLUMN = "label"
STATE_COLUMNS = ("Q1", "Q2", "Q3", "Q4", "Q5", "dQ1", "dQ2", "dQ3", "dQ4", "dQ5")
INITIAL_STATE_COLUMNS = tuple(f"S1_{name}" for name in STATE_COLUMNS)
COM_COLUMNS = ("S1_CoM_x", "S1_CoM_y", "S1_dCoM_x", "S1_dCoM_y")
CAPTURE_RATIO_COLUMN = "S1_capture_ratio"
# The PSV outcome of a labelled condition (``psv.outcome.PSVOutcome.record``).
OUTCOME_FIELDS = (
    ("cause", pa.string()),
    ("reason", pa.string()),
    ("margin", pa.float64()),
    ("d_cp_reference", pa.float64()),
    ("d_cp_S3", pa.float64()),
    ("violation_step1", pa.float64()),
    ("violation_step2", pa.float64()),
    ("constraint_violation_step1", pa.float64()),
    ("constraint_violation_step2", pa.float64()),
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

POOL_SCHEMA = pa.schema(
    [
        pa.field(ID_COLUMN, pa.int64(), nullable=False),
        *(pa.field(name, pa.float64(), nullable=False) for name in INITIAL_STATE_COLUMNS),
        *(pa.field(name, pa.float64(), nullable=False) for name in COM_COLUMNS),
        pa.field(CAPTURE_RATIO_COLUMN, pa.float64(), nullable=False),
    ]
)

RESULT_SCHEMA = pa.schema(
    [
        pa.field(ID_COLUMN, pa.int64(), nullable=False),
        *(pa.field(name, pa.float64(), nullable=False) for name in INITIAL_STATE_COLUMNS),
        pa.field("status", pa.string(), nullable=False),
        pa.field(LABEL_COLUMN, pa.int8()),
        *(pa.field(name, kind) for name, kind in OUTCOME_FIELDS),
        pa.field("n_samples", pa.int32()),
        *(pa.field(name, pa.list_(pa.float64())) for name in CHANNELS),
        pa.field("error", pa.string()),
    ]
)
LABELS_SCHEMA = pa.schema([f for f in RESULT_SCHEMA if f.name not in NONDETERMINISTIC_COLUMNS])
# The warm-start library's rows (psv/library.py): a library state, its cold-search outcome and,
# for a certificate on the default mesh, its plan (the decision vector); null otherwise.
LIBRARY_SCHEMA = pa.schema(
    [
        pa.field(ID_COLUMN, pa.int64(), nullable=False),
        *(pa.field(name, pa.float64(), nullable=False) for name in INITIAL_STATE_COLUMNS),
        pa.field("status", pa.string(), nullable=False),
        pa.field("plan", pa.list_(pa.float64())),
        pa.field("error", pa.string()),
    ]
)
TIMING_SCHEMA = pa.schema([pa.field(ID_COLUMN, pa.int64(), nullable=False),
                           pa.field("status", pa.string(), nullable=False),
                           pa.field("wall_time_s", pa.float64())])
STEPS_SCHEMA = pa.schema(
    [pa.field(LABEL_COLUMN, pa.int8(), nullable=False) if f.name == LABEL_COLUMN else f
     for f in LABELS_SCHEMA if f.name != "error"]
)
