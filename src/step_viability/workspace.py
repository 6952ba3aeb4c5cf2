"""The one way files are written, and read back.

Every file is written atomically (:func:`atomic_output`: a temporary file in the same
directory, fsynced, then renamed into place, parents created), so a reader sees the old file
or the new one, never a torn one, and deterministically, so equal contents give equal bytes:

- JSON (:func:`write_json`): indented, keys sorted unless the caller keeps its own order,
  numpy values and paths converted;
- CSV (:func:`write_csv`): no index, ``\\n`` line ends, floats round-tripping;
- parquet: :func:`write_table` and :func:`write_batches` with the dataset's fixed writer
  settings (``PARQUET_WRITE_OPTIONS``: zstd 3, dictionaries, statistics, format 2.6, data
  page v1) in row groups of ``OUTPUT_ROW_GROUP_SIZE`` rows built as single chunks;
  :func:`write_parquet` with the writer settings the caller gives;
- text, bytes and figures (:func:`write_text`, :func:`write_bytes`, :func:`write_figure`).

A light module (the standard library and pyarrow): the compute executor, the tracking code
and the dataset stages import it, and it imports nothing of this package. Where the files
live is :mod:`step_viability.paths`.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any, BinaryIO

import pyarrow as pa
import pyarrow.parquet as pq

if TYPE_CHECKING:
    import pandas as pd

TMP_PREFIX = ".tmp-"

# Writer settings of the dataset's parquet files and the executor's shards. Nothing here
# depends on time, host or chunk layout, so equal tables give equal bytes (for one pyarrow
# version: its version string is part of the parquet footer).
PARQUET_WRITE_OPTIONS: dict[str, Any] = {
    "version": "2.6",
    "compression": "zstd",
    "compression_level": 3,
    "use_dictionary": True,
    "write_statistics": True,
    "data_page_version": "1.0",
    "store_schema": True,
}
OUTPUT_ROW_GROUP_SIZE = 1024


@contextmanager
def atomic_output(path: Path) -> Iterator[BinaryIO]:
    """Yield a binary sink for ``path`` that becomes ``path`` only when the block succeeds:
    written to a temporary file in the same directory (created if needed), fsynced, then
    renamed into place, so readers see the old file or the new one, never a torn one."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp_path = path.with_name(f"{TMP_PREFIX}{path.name}")
    try:
        with open(tmp_path, "wb") as sink:
            yield sink
            sink.flush()
            os.fsync(sink.fileno())
        os.replace(tmp_path, path)
    finally:
        tmp_path.unlink(missing_ok=True)


def write_bytes(data: bytes, path: Path) -> None:
    """Write ``data`` to ``path`` atomically."""
    with atomic_output(path) as sink:
        sink.write(data)


def write_text(text: str, path: Path) -> None:
    """Write ``text`` to ``path`` as UTF-8, atomically."""
    write_bytes(text.encode(), path)


def json_text(data: Any, sort_keys: bool = True) -> str:
    """``data`` as indented JSON ending in a newline, keys sorted unless ``sort_keys`` is
    false (then in the mappings' own order); numpy values and paths are converted."""
    return json.dumps(data, indent=2, sort_keys=sort_keys, default=_json_default) + "\n"


def write_json(data: Any, path: Path, sort_keys: bool = True) -> None:
    """Write ``data`` as :func:`json_text` to ``path``, atomically."""
    write_text(json_text(data, sort_keys), path)


def _json_default(value: Any) -> Any:
    if hasattr(value, "tolist"):  # numpy arrays and scalars
        return value.tolist()
    if isinstance(value, Path):
        return str(value)
    raise TypeError(f"cannot write a {type(value).__name__} as JSON")


def read_json(path: Path) -> Any:
    """The parsed JSON file at ``path``."""
    return json.loads(path.read_text())


def read_optional_json(path: Path) -> Mapping[str, Any] | None:
    """The parsed JSON file at ``path``, or ``None`` when it does not exist."""
    return read_json(path) if path.is_file() else None


def write_csv(table: pd.DataFrame, path: Path) -> None:
    """Write ``table`` without its index, floats round-tripping (``repr`` precision),
    atomically."""
    write_text(table.to_csv(index=False, lineterminator="\n"), path)


def write_figure(figure: Any, path: Path, **savefig: Any) -> None:
    """Save the matplotlib ``figure`` to ``path`` in the format of its suffix, atomically;
    ``savefig`` are the options of ``Figure.savefig`` (dpi, bbox, metadata)."""
    with atomic_output(path) as sink:
        figure.savefig(sink, format=path.suffix.removeprefix("."), **savefig)


def write_parquet(table: pa.Table, path: Path, **write_options: Any) -> None:
    """Write ``table`` with ``pq.write_table(**write_options)`` (pyarrow's defaults unless
    given) to ``path``, atomically."""
    with atomic_output(path) as sink:
        pq.write_table(table, sink, **write_options)


def write_table(table: pa.Table, path: Path, schema: pa.Schema | None = None) -> None:
    """Write ``table`` (cast to ``schema``, default its own) to ``path`` with the dataset's
    settings (module docstring). The schema is part of the bytes: a table read back from
    parquet names its list items ``element`` where a ``pa.list_`` schema says ``item``."""
    write_batches([table], schema or table.schema, path)


def write_batches(tables: Iterable[pa.Table], schema: pa.Schema, path: Path) -> None:
    """Write the concatenation of ``tables`` (each cast to ``schema``) to ``path`` in row
    groups of ``OUTPUT_ROW_GROUP_SIZE`` rows, streaming: memory holds one row group plus
    one input table. The bytes depend on the rows only, not on how they are split."""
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
