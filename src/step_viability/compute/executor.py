"""Map an expensive per-condition task over many conditions on Dask distributed, with
retries, failure rows, a progress bar, and resumable sharded parquet output.

The task is any picklable ``fn(item) -> dict`` returning one result row per item; every
item carries an integer ``condition_id`` (a mapping key or an attribute) and every row a
``condition_id`` and a ``status``. Tasks run in single-threaded worker processes with
``OMP_NUM_THREADS=1`` (IPOPT is not thread-safe), on a ``LocalCluster`` by default or on
an existing cluster when a scheduler address is given.

Per-process setup: a task that needs an expensive object (a compiled optimal-control
problem, say) builds it in a module-level ``functools.lru_cache`` function, so each worker
process builds it once, on its first task, and reuses it::

    @functools.lru_cache(maxsize=1)
    def _solver(settings_json: str) -> Solver:   # hashable arguments
        return build_solver(json.loads(settings_json))

    def label_condition(item: dict, settings_json: str) -> dict:
        return _solver(settings_json).solve(item)

and is passed as ``functools.partial(label_condition, settings_json=...)``. Only the driver
(the process calling :func:`map_to_parquet`) writes files or logs to MLflow.
"""

from __future__ import annotations

import itertools
import logging
import math
import os
import time
from collections import Counter
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from numbers import Integral
from pathlib import Path
from typing import Any

import dask
import pyarrow as pa
from distributed import Client, Future, KilledWorker, LocalCluster, as_completed
from tqdm.auto import tqdm

from step_viability.compute.params import ComputeParams
from step_viability.compute.shards import (
    ERROR_COLUMN,
    FAILED_STATUS,
    ID_COLUMN,
    STATUS_COLUMN,
    open_shard_directory,
)

logger = logging.getLogger(__name__)

SCHEDULER_ADDRESS_ENV = "DASK_SCHEDULER_ADDRESS"
# Environment of LocalCluster worker processes: one thread for every numerical library.
WORKER_ENVIRONMENT = {
    "OMP_NUM_THREADS": "1",
    "MKL_NUM_THREADS": "1",
    "OPENBLAS_NUM_THREADS": "1",
}
# Dask's nanny spawns workers with MALLOC_TRIM_THRESHOLD_=65536 (distributed.yaml), so glibc
# returns freed memory to the kernel at once and IPOPT/MUMPS fault it in again: 3.7x the page
# faults and 1.21-1.26x the time per label on 1-2 workers (docs/compute.md). None unsets it.
NANNY_PRE_SPAWN_ENVIRONMENT = {"distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None}
# Dask's housekeeping at its default rates (an event-loop tick every 20 ms, a system monitor
# every 500 ms, the nanny's memory check every 100 ms, a stack sample of every task every
# 10 ms) took 7.6% of the workers' CPU and 4% of a core in the driver while two workers
# labelled; at these rates 4.0% and 1.2% (docs/compute.md). Tasks and results are unchanged.
QUIET_HOUSEKEEPING = {
    "distributed.admin.tick.interval": "1s",
    "distributed.admin.system-monitor.interval": "10s",
    "distributed.worker.memory.monitor-interval": "1s",
    "distributed.worker.profile.enabled": False,
}
WORKER_WAIT_TIMEOUT_S = 120.0
# Tasks in flight per worker thread: enough to keep a worker busy, few to run past a quota.
IN_FLIGHT_PER_THREAD = 2
WINDOW_REFRESH = 32  # results between two reads of the cluster's size

Item = Any
Row = dict[str, Any]
TaskFunction = Callable[[Item], Row]
FailureRowFunction = Callable[[Item, str], Row]


@dataclass(frozen=True)
class MapSummary:
    """What :func:`map_to_parquet` did: ``n_items`` rows were written (all items, or the
    prefix a ``quota`` stopped at), ``n_resumed`` of them were already done in the shards of
    an earlier run, ``n_computed`` tasks ran now (with a quota, a few of them past the
    prefix: kept in the shards, not written), ``status_counts`` counts the statuses of the
    consolidated output; ``stopped_by`` is the quota class of the prefix's last row when a
    quota stopped the map (the class whose count the stop fixed)."""

    output_path: Path
    n_items: int
    n_resumed: int
    n_computed: int
    status_counts: dict[str, int]
    wall_time_s: float
    stopped_by: str | None = None  # the class of the row that met the quota, if one did


def row_status(row: Mapping[str, Any]) -> str | None:
    """A row's status: the class a :class:`Quota` counts unless it says otherwise."""
    return row[STATUS_COLUMN]


@dataclass(frozen=True)
class Quota:
    """The stop of a sequential map: the shortest prefix holding ``counts[c]`` rows of every
    class c. A row's class is ``classify(row)``, which reads only the ``columns`` of the row
    (the status by default); a row of class None counts for no class."""

    counts: Mapping[str, int]
    columns: tuple[str, ...] = (STATUS_COLUMN,)
    classify: Callable[[Mapping[str, Any]], str | None] = row_status

    def __post_init__(self) -> None:
        if not self.counts or any(n < 1 for n in self.counts.values()):
            raise ValueError("a quota needs at least one class, each with a count >= 1, "
                             f"got {dict(self.counts)}")


def condition_id_of(item: Item) -> int:
    """The integer ``condition_id`` of an item: a mapping key or an attribute."""
    value = item[ID_COLUMN] if isinstance(item, Mapping) else getattr(item, ID_COLUMN)
    if isinstance(value, bool) or not isinstance(value, Integral):
        raise TypeError(f"{ID_COLUMN} must be an integer, got {value!r}")
    return int(value)


def resolve_scheduler_address(settings: ComputeParams) -> str | None:
    """The scheduler to use: ``settings.scheduler_address``, else ``DASK_SCHEDULER_ADDRESS``,
    else ``None`` (start a LocalCluster)."""
    return settings.scheduler_address or os.environ.get(SCHEDULER_ADDRESS_ENV) or None


def start_local_cluster(n_workers: int) -> LocalCluster:
    """A LocalCluster of ``n_workers`` single-threaded worker processes on 127.0.0.1, with
    one thread for OpenMP/BLAS and glibc's own malloc trimming (not Dask's
    ``MALLOC_TRIM_THRESHOLD_=65536``, see ``NANNY_PRE_SPAWN_ENVIRONMENT``). Its HTTP server
    (the dashboard, if bokeh is installed) takes a free port, logged at INFO. Dask's
    housekeeping runs at the slower rates of ``QUIET_HOUSEKEEPING``. Callers close it (it is
    a context manager). Scripts that start one need an ``if __name__ == "__main__":`` guard:
    workers are spawned."""
    with dask.config.set(NANNY_PRE_SPAWN_ENVIRONMENT | QUIET_HOUSEKEEPING):
        cluster = LocalCluster(
            n_workers=n_workers,
            threads_per_worker=1,
            processes=True,
            host="127.0.0.1",
            dashboard_address="127.0.0.1:0",
            env=WORKER_ENVIRONMENT,
        )
    logger.info("LocalCluster of %d workers, dashboard %s", n_workers, cluster.dashboard_link)
    return cluster


@contextmanager
def dask_client(settings: ComputeParams) -> Iterator[Client]:
    """A client of the cluster ``settings`` selects (see :func:`resolve_scheduler_address`),
    checked to have single-threaded workers with ``OMP_NUM_THREADS=1``. A LocalCluster
    started here is closed on exit; an existing cluster is left running."""
    address = resolve_scheduler_address(settings)
    if address is None:
        with start_local_cluster(settings.n_workers) as cluster, Client(cluster) as client:
            check_workers(client)
            yield client
    else:
        with Client(address) as client:
            check_workers(client)
            yield client


def _omp_num_threads() -> str | None:
    return os.environ.get("OMP_NUM_THREADS")


def check_workers(client: Client) -> None:
    """Wait for at least one worker, then raise ``RuntimeError`` unless every connected
    worker has one thread and ``OMP_NUM_THREADS=1`` (the solver is not thread-safe)."""
    client.wait_for_workers(1, timeout=WORKER_WAIT_TIMEOUT_S)
    workers = client.scheduler_info(n_workers=-1)["workers"]
    threaded = sorted(address for address, info in workers.items() if info["nthreads"] != 1)
    if threaded:
        raise RuntimeError(
            f"workers {threaded} run several threads; start them with `dask worker "
            "<scheduler> --nthreads 1` (the solver is not thread-safe)"
        )
    omp_threads = client.run(_omp_num_threads)
    wrong = {address: value for address, value in omp_threads.items() if value != "1"}
    if wrong:
        raise RuntimeError(
            f"workers need OMP_NUM_THREADS=1, found {wrong}; start them with "
            "`OMP_NUM_THREADS=1 dask worker ...` (the nanny sets it by default)"
        )


def _validated_row(row: Any, condition_id: int, schema: pa.Schema, origin: str) -> Row:
    """``row`` if it is a dict with this ``condition_id``, a string status and only schema
    columns; ``TypeError``/``ValueError`` naming the ``origin`` otherwise."""
    if not isinstance(row, dict):
        raise TypeError(f"{origin} returned {type(row).__name__} for condition {condition_id}")
    if row.get(ID_COLUMN) != condition_id:
        raise ValueError(f"{origin} returned {ID_COLUMN}={row.get(ID_COLUMN)!r} for "
                         f"condition {condition_id}")
    if not isinstance(row.get(STATUS_COLUMN), str):
        raise ValueError(f"{origin} returned no string {STATUS_COLUMN!r} for condition "
                         f"{condition_id}")
    unknown = sorted(set(row) - set(schema.names))
    if unknown:
        raise ValueError(f"{origin} returned columns {unknown} that are not in the schema")
    return row


def _failure_text(error: BaseException, retries: int) -> str:
    """The error text of a failure row: the exception, and how often the task was tried
    (a ``KilledWorker`` message already counts the worker deaths)."""
    text = f"{type(error).__name__}: {error}"
    if isinstance(error, KilledWorker):
        return text
    return f"{text} (gave up after {retries + 1} attempts)"


def _row_of(future: Future, item: Item, schema: pa.Schema, failure_row: FailureRowFunction,
            retries: int) -> Row:
    """The validated row of a completed future: the task's result, or the failure row of a
    task that kept raising. A cancelled or lost future stops the run (rerun to resume)."""
    condition_id = condition_id_of(item)
    if future.status == "finished":
        return _validated_row(future.result(), condition_id, schema, "the task")
    if future.status != "error":
        raise RuntimeError(f"task for condition {condition_id} ended as {future.status!r}; "
                           "rerun to resume")
    return _failure_row_of(failure_row, item, _failure_text(future.exception(), retries),
                           schema)


def _failure_row_of(failure_row: FailureRowFunction, item: Item, text: str,
                    schema: pa.Schema) -> Row:
    """``failure_row(item, text)``, checked: status ``failed`` and, when the schema has an
    ``error`` column, the text in it (a rerun tells a task that raised by it)."""
    row = _validated_row(failure_row(item, text), condition_id_of(item), schema, "failure_row")
    if row[STATUS_COLUMN] != FAILED_STATUS:
        raise ValueError(f"failure_row must return status {FAILED_STATUS!r}")
    if ERROR_COLUMN in schema.names and not row.get(ERROR_COLUMN):
        raise ValueError(f"failure_row must put the error text in {ERROR_COLUMN!r}: a rerun "
                         "tells a task that raised from a failed outcome by it")
    return row


class _Prefix:
    """The prefix of ``order`` a map writes: all of it without a ``quota``; with one, the
    shortest prefix whose classes hold every quota count (it grows as rows arrive)."""

    def __init__(self, order: list[int], quota: Quota | None) -> None:
        self.order, self.quota = order, dict(quota.counts) if quota else {}
        self.classes: dict[int, str | None] = {}
        self.length = 0  # the classes of order[:length] are all known
        self.counts: Counter[str | None] = Counter()

    def add(self, classes: Mapping[int, str | None]) -> None:
        self.classes.update(classes)
        while (not self.complete and self.length < len(self.order)
               and self.order[self.length] in self.classes):
            self.counts[self.classes[self.order[self.length]]] += 1
            self.length += 1

    @property
    def complete(self) -> bool:
        """Every quota count is met by ``order[:length]``, or every class is known."""
        return self.stopped_by is not None or self.length == len(self.order)

    @property
    def stopped_by(self) -> str | None:
        """The class of the row that met the quota, or None (no quota, or not met)."""
        met = bool(self.quota) and all(self.counts[c] >= n for c, n in self.quota.items())
        return self.classes[self.order[self.length - 1]] if met else None

    @property
    def ids(self) -> list[int]:
        """The ids to write: ``order[:length]`` with a quota, all of ``order`` without."""
        return self.order[:self.length] if self.quota else self.order

    def projected_length(self) -> int:
        """The expected length: all items without a quota; with one, the known prefix
        scaled by the slowest status's count so far against its quota."""
        if not self.quota or self.length == 0:
            return len(self.order)
        scale = max(n / max(self.counts[c], 1) for c, n in self.quota.items())
        return min(len(self.order), max(self.length, math.ceil(self.length * scale)))


def map_to_parquet(
    task: TaskFunction,
    items: Sequence[Item],
    *,
    schema: pa.Schema,
    failure_row: FailureRowFunction,
    shard_dir: Path,
    output_path: Path,
    fingerprint: str,
    settings: ComputeParams | None = None,
    progress: bool = True,
    description: str = "tasks",
    quota: Quota | None = None,
) -> MapSummary:
    """Run ``task`` on every item not already done and write all rows to ``output_path``.

    Rows are written to ``shard_dir`` in shards of ``settings.shard_size`` as they arrive
    (declare it ``persist: true`` in DVC). On start, the ids whose latest shard row is final
    are skipped (``ShardDirectory.finished_statuses``): an interrupted run, even by SIGKILL,
    resumes where it stopped, and the failure rows of tasks that raised are tried again,
    while a ``failed`` outcome the task returned itself (no ``error`` text) is kept. Shards
    written for another ``fingerprint`` (see
    :func:`~step_viability.compute.shards.fingerprint_of`) or schema are deleted first.

    A task that raises is retried ``settings.retries`` times by Dask; if it still raises,
    ``failure_row(item, error_text)`` (which must return status ``failed``, and the text in
    the ``error`` column when the schema has one) takes its place. ``output_path`` gets the
    latest row of every item, sorted by ``condition_id``, byte-identical for equal rows
    whatever the interruptions. A progress bar shows ETA and running status counts.
    No cluster is started when every item is already done.

    Items run in their order, ``IN_FLIGHT_PER_THREAD`` per worker thread in flight at a
    time. With a ``quota`` (:class:`Quota`: class → count) the map is sequential: it stops at
    the shortest prefix of ``items`` whose rows hold at least the quota's count of every
    class in it (or at all items), cancels what is still running and writes that prefix
    only. The prefix
    depends on the rows alone, not on their timing, so the output is the same whatever the
    interruptions. The bar's total is then the prefix length projected from the counts
    known at the start (all items when none is), and it never shrinks while the map runs.
    """
    started = time.perf_counter()
    settings = settings or ComputeParams()
    items_by_id: dict[int, Item] = {}
    for item in items:
        condition_id = condition_id_of(item)
        if condition_id in items_by_id:
            raise ValueError(f"duplicate {ID_COLUMN} {condition_id} among the items")
        items_by_id[condition_id] = item
    prefix = _Prefix(list(items_by_id), quota)
    classify = quota.classify if quota else row_status
    columns = tuple(dict.fromkeys((STATUS_COLUMN, *(quota.columns if quota else ()))))

    shards = open_shard_directory(shard_dir, schema, fingerprint, settings.shard_size)
    finished = {condition_id: row for condition_id, row in shards.finished_rows(columns).items()
                if condition_id in items_by_id}
    done = {condition_id: row[STATUS_COLUMN] for condition_id, row in finished.items()}
    prefix.add({condition_id: classify(row) for condition_id, row in finished.items()})
    to_run = [] if prefix.complete else [item for i, item in items_by_id.items()
                                         if i not in done]
    status_counts = Counter(done.values())
    logger.info("%d items: %d done in %s, %d to run at most", len(items_by_id), len(done),
                shard_dir, len(to_run))

    n_computed = 0
    if to_run:
        # a bad failure_row would only show once a task kept raising, maybe hours in
        _failure_row_of(failure_row, to_run[0], "a check of failure_row", schema)
        pending = iter(to_run)
        with (
            dask_client(settings) as client,
            tqdm(total=prefix.projected_length(), initial=len(done), desc=description,
                 unit="task", disable=not progress, dynamic_ncols=True) as bar,
        ):
            in_flight: dict[str, tuple[Future, Item]] = {}
            completed = as_completed()

            window = 0

            def top_up(refresh: bool) -> None:
                """Submit items until the window is full; ``refresh`` sizes it to the cluster
                first (workers may join or leave during the run)."""
                nonlocal window
                if refresh:
                    window = IN_FLIGHT_PER_THREAD * max(1, sum(client.nthreads().values()))
                for item in itertools.islice(pending, max(0, window - len(in_flight))):
                    future = client.submit(task, item, retries=settings.retries, pure=False)
                    in_flight[future.key] = (future, item)
                    completed.add(future)

            def record(future: Future) -> None:
                nonlocal n_computed
                _, item = in_flight.pop(future.key)
                row = _row_of(future, item, schema, failure_row, settings.retries)
                shards.add(row)
                n_computed += 1
                status_counts[row[STATUS_COLUMN]] += 1
                prefix.add({row[ID_COLUMN]: classify(row)})

            top_up(refresh=True)
            try:
                for n_arrived, future in enumerate(completed, start=1):
                    record(future)
                    bar.total = max(bar.total, bar.n + 1)  # a total that never shrinks
                    bar.set_postfix(dict(sorted(status_counts.items())), refresh=False)
                    bar.update(1)
                    if prefix.complete:
                        # keep what has already arrived, cancel what still runs
                        for ready in completed.next_batch(block=False):
                            record(ready)
                        client.cancel([f for f, _ in in_flight.values()])
                        break
                    top_up(refresh=n_arrived % WINDOW_REFRESH == 0)
            finally:
                shards.flush()

    written = prefix.ids
    final_counts = shards.consolidate(written, output_path)
    return MapSummary(
        output_path=output_path,
        n_items=len(written),
        n_resumed=len(done.keys() & set(written)),
        n_computed=n_computed,
        status_counts=final_counts,
        wall_time_s=time.perf_counter() - started,
        stopped_by=prefix.stopped_by,
    )
