"""Feature tables on disk: read the step table's series, write one feature table per family.

Step table (``data/steps.parquet``): one row per step, ``condition_id`` (int64), ``label``
(int8) and each series as an Arrow ``list<double>`` (1 kHz samples, ragged). Feature table:
``condition_id``, ``label`` and one float64 column per feature, rows sorted by ``condition_id``;
the family's definition is stored in the schema metadata under ``step_viability.features``.
Both files are written atomically by ``step_viability.workspace``: the table with pyarrow's
default writer settings (snappy), the issues as JSON in their own key order.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
from pydantic import BaseModel

from step_viability.features.extract import (
    ExtractionPlan,
    RaggedSeries,
    extract_ragged,
    not_computed,
)
from step_viability.features.params import FeatureConfigError
from step_viability.workspace import write_json, write_parquet

METADATA_KEY = b"step_viability.features"


@dataclass(frozen=True, eq=False)
class StepTable:
    condition_id: npt.NDArray[np.int64]
    label: npt.NDArray[np.int8]
    series: dict[str, RaggedSeries]


def _ragged(column: pa.ChunkedArray) -> RaggedSeries:
    lists = column.combine_chunks()
    if lists.null_count:
        lists = pc.if_else(pc.is_null(lists), pa.scalar([], type=lists.type), lists)
    values = lists.values.to_numpy(zero_copy_only=False).astype(np.float64, copy=False)
    return RaggedSeries(values, lists.offsets.to_numpy().astype(np.int64))


def read_step_table(path: Path | str, series: Sequence[str]) -> StepTable:
    """``condition_id``, ``label`` and the given series of the step table at ``path``."""
    wanted = ["condition_id", "label", *series]
    present = pq.read_schema(path).names
    missing = [name for name in wanted if name not in present]
    if missing:
        raise FeatureConfigError(
            f"{path}: missing columns {missing}; present: {', '.join(present)}"
        )
    table = pq.read_table(path, columns=wanted)
    return StepTable(
        condition_id=table["condition_id"].to_numpy().astype(np.int64),
        label=table["label"].to_numpy().astype(np.int8),
        series={name: _ragged(table[name]) for name in series},
    )


def _plain(value: Any) -> Any:
    return value.model_dump() if isinstance(value, BaseModel) else value


def describe(plan: ExtractionPlan) -> list[dict[str, Any]]:
    """Label, name and full parameters of every feature of ``plan``, JSON-ready."""
    return [
        {
            "label": task.label,
            "name": task.feature.name,
            "params": {key: _plain(value) for key, value in task.feature.params.items()},
        }
        for task in plan.tasks
    ]


def feature_table(
    steps: StepTable, plan: ExtractionPlan, family: str
) -> tuple[pa.Table, dict[str, Any]]:
    """The feature table of ``steps`` (sorted by ``condition_id``) and the report of the
    features that could not be computed, by column, as lists of ``condition_id``."""
    values = extract_ragged(plan, steps.series)
    order = np.argsort(steps.condition_id, kind="stable")
    condition_id, values = steps.condition_id[order], values[order]
    columns: dict[str, pa.Array] = {
        "condition_id": pa.array(condition_id, pa.int64()),
        "label": pa.array(steps.label[order], pa.int8()),
    }
    columns.update({name: pa.array(values[:, c]) for c, name in enumerate(plan.columns)})
    definition = {"family": family, "series": list(plan.series), "features": describe(plan)}
    table = pa.table(columns).replace_schema_metadata(
        {METADATA_KEY: json.dumps(definition, sort_keys=True).encode()}
    )
    issues = {
        "family": family,
        "n_steps": int(condition_id.size),
        "policy": "NaN where a feature is undefined for the series: see docs/features.md",
        "not_computed": not_computed(plan.columns, condition_id, values),
    }
    return table, issues


def write_feature_table(
    table: pa.Table, issues: dict[str, Any], table_path: Path, issues_path: Path
) -> None:
    """Write the feature table and its issues report (module docstring), atomically."""
    write_parquet(table, table_path)
    write_json(issues, issues_path, sort_keys=False)
