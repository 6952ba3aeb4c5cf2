"""The workspace on disk: where every stage's inputs and outputs live (:class:`Layout`, the
one path table; ``dvc.yaml`` declares the same paths), the command line every stage shares
(:func:`stage_parser`), and the one way files are written.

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
and the dataset stages import it, and it imports nothing of this package.
"""

from __future__ import annotations

import argparse
import json
import os
from collections.abc import Iterable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, BinaryIO

import pyarrow as pa
import pyarrow.parquet as pq

if TYPE_CHECKING:
    import pandas as pd

TMP_PREFIX = ".tmp-"
DEFAULT_REPORTS = Path("reports")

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


def stage_parser(doc: str, n_jobs_help: str | None = "forest threads",
                 family_help: str | None = None) -> argparse.ArgumentParser:
    """The arguments of every stage: ``--params``, ``--root`` (the workspace),
    ``--n-jobs`` when ``n_jobs_help`` is given and ``--family`` when ``family_help`` is; the
    description is the first line of ``doc``."""
    parser = argparse.ArgumentParser(description=doc.splitlines()[0])
    parser.add_argument("--params", type=Path, default=Path("params.yaml"))
    parser.add_argument("--root", type=Path, default=Path("."), help="the workspace")
    if n_jobs_help is not None:
        parser.add_argument("--n-jobs", type=int, default=1, help=n_jobs_help)
    if family_help is not None:
        parser.add_argument("--family", required=True, help=family_help)
    return parser


def checked_family(parser: argparse.ArgumentParser, family: str, choices: Sequence[str]) -> str:
    """``family`` when it is one of ``choices`` (the keys of ``features.families``, and for
    the train stage the initial-state baseline ``initial``); else the parser exits naming
    the choices."""
    if family not in choices:
        parser.error(f"--family {family!r}: not one of {list(choices)}")
    return family


@dataclass(frozen=True)
class Layout:
    """Every input and output path of the stages, under ``root`` (the workspace: the
    directory of ``dvc.yaml``). ``reports`` is the profile's results directory relative to
    ``root`` (params ``reports``: ``reports`` for the quick profile, ``reports/paper`` for the
    paper's), so two profiles' committed results live side by side; ``data/`` and
    ``models/`` are DVC's cache-backed workspace, shared by the profiles."""

    root: Path = Path(".")
    reports: Path = DEFAULT_REPORTS

    @property
    def reports_dir(self) -> Path:
        return self.root / self.reports

    @property
    def profile_record(self) -> Path:
        """The profile stage's record of the active profile (checked before any stage)."""
        return self.root / "data" / "profile.json"

    @property
    def conditions(self) -> Path:
        """The pool of the conditions stage."""
        return self.root / "data" / "conditions.parquet"

    @property
    def library_shards(self) -> Path:
        """The library stage's result shards (a persistent DVC output: resumable)."""
        return self.root / "data" / "psv_library" / "shards"

    @property
    def plan_library(self) -> Path:
        """The warm-start library of certified plans (psv/library.py)."""
        return self.root / "data" / "psv_library.parquet"

    @property
    def label_shards(self) -> Path:
        """The label stage's result shards (a persistent DVC output: resumable)."""
        return self.root / "data" / "labels" / "shards"

    @property
    def label_timing(self) -> Path:
        """The label stage's wall times (not deterministic, not cached)."""
        return self.root / "data" / "labels" / "timing.parquet"

    @property
    def labels(self) -> Path:
        return self.root / "data" / "labels.parquet"

    @property
    def steps(self) -> Path:
        return self.root / "data" / "steps.parquet"

    @property
    def holdout(self) -> Path:
        """The held-out set of continuous states (docs/holdout.md), keyed by holdout_id."""
        return self.root / "data" / "holdout.parquet"

    @property
    def holdout_dir(self) -> Path:
        """The holdout stage's shards (persistent), wall times and sampler record."""
        return self.root / "data" / "holdout"

    def holdout_result(self, name: str) -> Path:
        """``scores`` or ``metrics`` of the holdout_score stage, or ``cv_groups``: the
        grouped against random CV."""
        return self.reports_dir / "holdout" / f"{name}.json"

    def features(self, family: str) -> Path:
        return self.root / "data" / "features" / f"{family}.parquet"

    def feature_issues(self, family: str) -> Path:
        """The steps where a feature of ``family`` could not be computed."""
        return self.root / "data" / "features" / f"{family}.issues.json"

    @property
    def dataset_dir(self) -> Path:
        return self.reports_dir / "dataset"

    def dataset_report(self, name: str) -> Path:
        """``conditions``, ``labels``, ``solver_time`` or ``balance``: a dataset stage's
        summary."""
        return self.dataset_dir / f"{name}.json"

    @property
    def solver_time_figure(self) -> Path:
        return self.dataset_dir / "solver_time.png"

    def oof(self, name: str) -> Path:
        return self.reports_dir / "oof" / f"{name}.csv"

    def metrics(self, name: str) -> Path:
        return self.reports_dir / "metrics" / f"{name}.json"

    def roc(self, name: str) -> Path:
        return self.reports_dir / "plots" / f"roc_{name}.csv"

    def model(self, name: str) -> Path:
        return self.root / "models" / f"{name}.skops"

    @property
    def importance_dir(self) -> Path:
        return self.reports_dir / "importance"

    def importance(self, family: str) -> Path:
        """The importance stage of ``family``: ranking, per-series and top-k tables."""
        return self.importance_dir / family / "importance.json"

    def shap(self, family: str) -> Path:
        return self.importance_dir / family / "shap.csv"

    @property
    def ablation_dir(self) -> Path:
        return self.reports_dir / "ablation"

    def ablation_metrics(self, family: str) -> Path:
        """The DVC metrics of ablate@<family>: per arm the 8 metrics, with ``k``."""
        return self.ablation_dir / family / "metrics.json"

    def ablation_details(self, family: str) -> Path:
        return self.ablation_dir / family / "details.json"

    def ablation_oof(self, family: str) -> Path:
        return self.ablation_dir / family / "oof.csv"

    def ablation_roc(self, family: str) -> Path:
        return self.ablation_dir / family / "roc.csv"

    @property
    def tuning_dir(self) -> Path:
        return self.reports_dir / "tuning"

    def tuning(self, family: str) -> Path:
        return self.tuning_dir / f"{family}.json"

    @property
    def baseline_dir(self) -> Path:
        """A committed snapshot of an earlier run's results (labels.json, findings.json,
        metrics/<name>.json, about.json) that the report compares this run with."""
        return self.reports_dir / "baseline"

    @property
    def label_audit(self) -> Path:
        """The label audit (``benchmarks/label_audit.py --json``), committed with the labels."""
        return self.root / DEFAULT_REPORTS / "benchmarks" / "label_audit.json"

    @property
    def report(self) -> Path:
        return self.reports_dir / "report.md"

    @property
    def figures_dir(self) -> Path:
        return self.reports_dir / "figures"

    @property
    def findings(self) -> Path:
        return self.reports_dir / "findings.json"

    @property
    def champion_dir(self) -> Path:
        return self.root / "models" / "champion"

    @property
    def embedded_dir(self) -> Path:
        return self.root / "models" / "embedded"

    @property
    def serving_dir(self) -> Path:
        return self.reports_dir / "serving"

    @property
    def champion_record(self) -> Path:
        return self.serving_dir / "champion.json"

    def run_record(self, stage: str) -> Path:
        """The run-id record of ``stage`` (``tracking``): declare it in the stage's ``outs``."""
        return self.reports_dir / "runs" / f"{stage}.json"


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
