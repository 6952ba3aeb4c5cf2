"""Result shards: atomic parquet files that make a long map resumable, and their
deterministic consolidation into one file sorted by ``condition_id``.

A shard directory holds ``manifest.json`` (the fingerprint of the inputs that give the
rows their meaning) and ``shard-<sequence>.parquet`` files written atomically
(``workspace.atomic_output``: a temporary name, then ``os.replace``), so that a killed
writer leaves either a whole shard or none. Shards
are numbered in the order they were written, across runs; when one ``condition_id``
appears in several shards (the failure row of a task that raised, recomputed by a later
run), the latest wins.
"""

from __future__ import annotations

import functools
import hashlib
import json
import logging
from collections import Counter
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
from pydantic import BaseModel

from step_viability.workspace import (
    OUTPUT_ROW_GROUP_SIZE,
    PARQUET_WRITE_OPTIONS,
    TMP_PREFIX,
    write_batches,
    write_json,
    write_parquet,
)

logger = logging.getLogger(__name__)

ID_COLUMN = "condition_id"
STATUS_COLUMN = "status"
FAILED_STATUS = "failed"
ERROR_COLUMN = "error"  # the error text of a task that kept raising (``failure_row``)

MANIFEST_NAME = "manifest.json"
SHARD_PREFIX = "shard-"
SHARD_SUFFIX = ".parquet"
SHARD_READ_CACHE_SIZE = 16


def fingerprint_of(*parts: Any) -> str:
    """SHA-256 of a canonical JSON form of ``parts``.

    Use it for the ``fingerprint`` of a map: pass everything that changes what a result
    row means (solver parameters, grid parameters, a code version). Accepts JSON values,
    pydantic models and paths; anything else raises ``TypeError`` rather than hashing an
    unstable ``repr``.
    """

    def to_json(value: Any) -> Any:
        if isinstance(value, BaseModel):
            return value.model_dump(mode="json")
        if isinstance(value, Path):
            return str(value)
        raise TypeError(f"cannot fingerprint a {type(value).__name__}: pass JSON values")

    canonical = json.dumps(parts, sort_keys=True, default=to_json, separators=(",", ":"))
    return hashlib.sha256(canonical.encode()).hexdigest()


def validate_result_schema(schema: pa.Schema) -> None:
    """Raise ``ValueError`` unless ``schema`` has an integer ``condition_id`` and a string
    ``status`` column, the two columns the executor relies on."""
    names = set(schema.names)
    if ID_COLUMN not in names or not pa.types.is_integer(schema.field(ID_COLUMN).type):
        raise ValueError(f"the result schema needs an integer {ID_COLUMN!r} column")
    status_type = schema.field(STATUS_COLUMN).type if STATUS_COLUMN in names else None
    if status_type is None or not (
        pa.types.is_string(status_type) or pa.types.is_large_string(status_type)
    ):
        raise ValueError(f"the result schema needs a string {STATUS_COLUMN!r} column")


def _shard_sequence(path: Path) -> int | None:
    """The sequence number in a shard's name, ``None`` for any other file."""
    number = path.name.removeprefix(SHARD_PREFIX).removesuffix(SHARD_SUFFIX)
    is_shard = path.name.startswith(SHARD_PREFIX) and path.name.endswith(SHARD_SUFFIX)
    return int(number) if is_shard and number.isdigit() else None


def list_shards(directory: Path) -> list[Path]:
    """The shard files of ``directory``, oldest first."""
    shards = [path for path in directory.iterdir() if _shard_sequence(path) is not None]
    return sorted(shards, key=_shard_sequence)


@dataclass
class ShardDirectory:
    """A directory of result shards for one schema and one input fingerprint.

    Create it with :func:`open_shard_directory`. ``add`` buffers rows and writes a shard
    every ``shard_size`` rows; ``flush`` writes what is buffered.
    """

    path: Path
    schema: pa.Schema
    shard_size: int
    next_sequence: int = 0
    _buffer: list[dict[str, Any]] = field(default_factory=list, init=False, repr=False)

    def add(self, row: dict[str, Any]) -> None:
        """Buffer one result row; write a shard when ``shard_size`` rows are buffered."""
        self._buffer.append(row)
        if len(self._buffer) >= self.shard_size:
            self.flush()

    def flush(self) -> None:
        """Write the buffered rows as one shard (nothing when the buffer is empty)."""
        if not self._buffer:
            return
        table = pa.Table.from_pylist(self._buffer, schema=self.schema)
        name = f"{SHARD_PREFIX}{self.next_sequence:08d}{SHARD_SUFFIX}"
        write_parquet(table, self.path / name, row_group_size=len(table),
                      **PARQUET_WRITE_OPTIONS)
        self.next_sequence += 1
        self._buffer.clear()

    def finished_statuses(self) -> dict[int, str]:
        """``condition_id -> status`` of every id whose latest shard row is final
        (:meth:`finished_rows`)."""
        return {condition_id: row[STATUS_COLUMN]
                for condition_id, row in self.finished_rows((STATUS_COLUMN,)).items()}

    def finished_rows(self, columns: Sequence[str]) -> dict[int, dict[str, Any]]:
        """``condition_id -> {column: value}`` (of ``columns``, which must hold the status)
        of every id whose latest shard row is final: any status but ``failed``, or
        ``failed`` with no (or an empty) ``error`` text, an outcome the task itself
        returned, which a rerun of the same deterministic task would repeat. The failure row
        of a task that raised carries its error text and is left out, so it is tried again;
        without an ``error`` column in the schema every failed row is. (So a task should not
        put text in ``error`` of a ``failed`` outcome it returns.)

        A shard that cannot be read (truncated or corrupt: not written by this module, or
        damaged on disk) is deleted with a warning; its rows are then simply missing and
        get recomputed.
        """
        columns = list(dict.fromkeys(columns))
        if STATUS_COLUMN not in columns:
            raise ValueError(f"finished_rows needs the {STATUS_COLUMN!r} column")
        has_error = ERROR_COLUMN in self.schema.names
        read = [ID_COLUMN, *columns] + [ERROR_COLUMN] * (has_error and ERROR_COLUMN
                                                          not in columns)
        latest: dict[int, tuple[dict[str, Any], bool]] = {}
        for shard in list_shards(self.path):
            try:
                table = pq.read_table(shard, columns=read)
            except (pa.ArrowException, OSError) as error:
                logger.warning("deleting unreadable shard %s (%s); its rows will be recomputed",
                               shard, error)
                shard.unlink()
                continue
            raised = ([bool(text) for text in table[ERROR_COLUMN].to_pylist()] if has_error
                      else [True] * len(table))
            rows = table.select(columns).to_pylist()
            latest.update(zip(table[ID_COLUMN].to_pylist(), zip(rows, raised, strict=True),
                              strict=True))
        return {condition_id: row for condition_id, (row, raised) in latest.items()
                if row[STATUS_COLUMN] != FAILED_STATUS or not raised}

    def consolidate(self, condition_ids: Iterable[int], output_path: Path) -> dict[str, int]:
        """Write the latest row of each of ``condition_ids`` to ``output_path``, sorted by
        ``condition_id``, with the fixed writer settings and row groups of
        ``OUTPUT_ROW_GROUP_SIZE`` rows of ``workspace.write_batches``, so equal rows give
        byte-identical files whatever the shard layout. Memory holds one row group and a
        few shards, not the whole result. Returns the count of each status. Raises
        ``ValueError`` when an id has no row."""
        wanted = np.fromiter(sorted(set(condition_ids)), dtype=np.int64)
        shards = list_shards(self.path)
        shard_numbers, row_numbers, ids = _row_index(shards)
        # Latest row per id: sort stably by id, keep the last row of each run of equal ids.
        order = np.lexsort((np.arange(len(ids)), ids))
        ids, shard_numbers, row_numbers = ids[order], shard_numbers[order], row_numbers[order]
        is_last = np.append(ids[1:] != ids[:-1], True) if len(ids) else np.zeros(0, bool)
        keep = is_last & np.isin(ids, wanted)
        ids, shard_numbers, row_numbers = ids[keep], shard_numbers[keep], row_numbers[keep]
        missing = np.setdiff1d(wanted, ids)
        if len(missing):
            raise ValueError(f"{len(missing)} ids have no result row, e.g. {missing[:5].tolist()}")

        read_shard = functools.lru_cache(maxsize=SHARD_READ_CACHE_SIZE)(
            lambda number: pq.read_table(shards[number]).cast(self.schema)
        )
        status_counts: Counter[str] = Counter()

        def groups() -> Iterator[pa.Table]:
            for start in range(0, len(ids), OUTPUT_ROW_GROUP_SIZE):
                group = slice(start, start + OUTPUT_ROW_GROUP_SIZE)
                pieces = [
                    read_shard(int(number)).take(row_numbers[group][shard_numbers[group] == number])
                    for number in np.unique(shard_numbers[group])
                ]
                table = pa.concat_tables(pieces).sort_by(ID_COLUMN)
                status_counts.update(table[STATUS_COLUMN].to_pylist())
                yield table

        write_batches(groups(), self.schema, output_path)
        return dict(sorted(status_counts.items()))


def _row_index(shards: list[Path]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(shard number, row number within the shard, condition_id) of every shard row."""
    shard_numbers, row_numbers, ids = [], [], []
    for number, shard in enumerate(shards):
        shard_ids = pq.read_table(shard, columns=[ID_COLUMN])[ID_COLUMN].to_numpy()
        shard_numbers.append(np.full(len(shard_ids), number, dtype=np.int64))
        row_numbers.append(np.arange(len(shard_ids), dtype=np.int64))
        ids.append(shard_ids.astype(np.int64))
    if not ids:
        return (np.zeros(0, np.int64),) * 3
    return np.concatenate(shard_numbers), np.concatenate(row_numbers), np.concatenate(ids)


def open_shard_directory(
    path: Path, schema: pa.Schema, fingerprint: str, shard_size: int
) -> ShardDirectory:
    """Open (creating it if needed) the shard directory ``path`` for rows of ``schema``.

    Leftover temporary files of a killed writer are removed. When the directory was
    written for another ``fingerprint`` or schema (DVC keeps a ``persist: true`` output
    across parameter changes), its shards are stale: they are deleted, with a warning,
    and the map starts afresh.
    """
    validate_result_schema(schema)
    path.mkdir(parents=True, exist_ok=True)
    for leftover in path.glob(f"{TMP_PREFIX}*"):
        leftover.unlink()
    manifest = {"fingerprint": fingerprint, "schema": schema.to_string()}
    manifest_path = path / MANIFEST_NAME
    shards = list_shards(path)
    if _read_manifest(manifest_path) != manifest:
        if shards:
            logger.warning("%s holds %d shards of other inputs or another schema: deleting them",
                           path, len(shards))
        for shard in shards:
            shard.unlink()
        shards = []
        write_json(manifest, manifest_path)
    next_sequence = _shard_sequence(shards[-1]) + 1 if shards else 0
    return ShardDirectory(path=path, schema=schema, shard_size=shard_size,
                          next_sequence=next_sequence)


def _read_manifest(path: Path) -> Mapping[str, Any] | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None
