"""Parquet files of the dataset pipeline, written so that equal tables give equal bytes.

Every file goes through :func:`write_table`: the executor's fixed writer settings
(``PARQUET_WRITE_OPTIONS``: zstd 3, dictionaries, statistics, format 2.6, data page v1),
row groups of ``OUTPUT_ROW_GROUP_SIZE`` rows built as single chunks, and an atomic rename.
The schemas of the three tables are documented in docs/dataset.md.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from step_viability.compute.shards import (
    OUTPUT_ROW_GROUP_SIZE,
    PARQUET_WRITE_OPTIONS,
    atomic_output,
)


def write_table(table: pa.Table, path: Path, schema: pa.Schema | None = None) -> None:
    """Write ``table`` (cast to ``schema``, default its own) to ``path`` deterministically
    (atomic; parents created). The schema is part of the bytes: a table read back from
    parquet names its list items ``element`` where a ``pa.list_`` schema says ``item``."""
    write_batches([table], schema or table.schema, path)


def write_batches(tables: Iterable[pa.Table], schema: pa.Schema, path: Path) -> None:
    """Write the concatenation of ``tables`` (each cast to ``schema``) to ``path`` in row
    groups of ``OUTPUT_ROW_GROUP_SIZE`` rows, streaming: memory holds one row group plus
    one input table. The bytes depend on the rows only, not on how they are split."""
    path.parent.mkdir(parents=True, exist_ok=True)
    pending: list[pa.Table] = []
    n_pending = 0
    with (
        atomic_output(path) as sink,
        pq.ParquetWriter(sink, schema, **PARQUET_WRITE_OPTIONS) as writer,
    ):
        for table in tables:
            pending.append(table.select(schema.names).cast(schema))
            n_pending += len(table)
            while n_pending >= OUTPUT_ROW_GROUP_SIZE:
                merged = pa.concat_tables(pending)
                group = merged.slice(0, OUTPUT_ROW_GROUP_SIZE).combine_chunks()
                writer.write_table(group, row_group_size=OUTPUT_ROW_GROUP_SIZE)
                rest = merged.slice(OUTPUT_ROW_GROUP_SIZE)
                pending, n_pending = [rest], len(rest)
        if n_pending:
            tail = pa.concat_tables(pending).combine_chunks()
            writer.write_table(tail, row_group_size=OUTPUT_ROW_GROUP_SIZE)


def row_groups(path: Path, columns: Sequence[str] | None = None) -> Iterable[pa.Table]:
    """The row groups of the parquet file ``path``, one table at a time."""
    source = pq.ParquetFile(path)
    for index in range(source.num_row_groups):
        yield source.read_row_group(index, columns=list(columns) if columns else None)


def write_json(data: Any, path: Path) -> None:
    """Write ``data`` as sorted, indented JSON (numpy values converted), atomically."""
    text = json.dumps(data, indent=2, sort_keys=True, default=_json_default) + "\n"
    path.parent.mkdir(parents=True, exist_ok=True)
    with atomic_output(path) as sink:
        sink.write(text.encode())


def _json_default(value: Any) -> Any:
    if hasattr(value, "tolist"):  # numpy arrays and scalars
        return value.tolist()
    raise TypeError(f"cannot write a {type(value).__name__} as JSON")
