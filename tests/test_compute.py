"""The Dask executor against real clusters: a LocalCluster, and a scheduler with two
workers started with the ``dask scheduler`` / ``dask worker`` commands.

Task functions used by workers live in this module; the workers import it (the LocalCluster
ones inherit ``sys.path``, the command-line ones get it through ``PYTHONPATH``).
"""

from __future__ import annotations

import contextlib
import functools
import hashlib
import itertools
import math
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import dask
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from distributed import Client, LocalCluster
from pydantic import ValidationError

from step_viability.compute.executor import (
    QUIET_HOUSEKEEPING,
    WORKER_ENVIRONMENT,
    Quota,
    _Prefix,
    map_to_parquet,
    resolve_scheduler_address,
    start_local_cluster,
)
from step_viability.compute.params import ComputeParams
from step_viability.compute.shards import open_shard_directory
from step_viability.compute.synthetic import RESULT_SCHEMA as SYNTHETIC_SCHEMA
from step_viability.compute.synthetic import cpu_bound_task
from step_viability.compute.synthetic import failure_row as synthetic_failure_row

TESTS_DIR = Path(__file__).resolve().parent
DASK_COMMAND = str(Path(sys.executable).with_name("dask"))
# Set in the environment of the command-line workers: a task can tell where it ran.
WORKER_MARKER_ENV = "STEP_VIABILITY_TEST_WORKER"
EXTERNAL_WORKER_MARKER = "external"
STARTUP_DEADLINE_S = 120.0  # a guard against hanging, not a performance assertion

SCHEMA = pa.schema(
    [
        pa.field("condition_id", pa.int64(), nullable=False),
        pa.field("status", pa.string(), nullable=False),
        pa.field("value", pa.float64()),
        pa.field("attempt", pa.int64()),
        pa.field("error", pa.string()),
    ]
)


class InjectedFaultError(RuntimeError):
    """The error the faulty test tasks raise."""


def make_items(n: int) -> list[dict[str, Any]]:
    """Items with a payload the task must use, so a row proves its item reached the worker."""
    return [{"condition_id": i, "offset": 0.25 * i} for i in range(n)]


def quick_row(item: dict[str, Any]) -> dict[str, Any]:
    """A cheap deterministic result row."""
    value = math.sin(1.7 * item["condition_id"] + item["offset"])
    return {"condition_id": item["condition_id"], "status": "stable" if value > 0 else "unstable",
            "value": value, "attempt": 1, "error": None}


def failure_row(item: dict[str, Any], error_text: str) -> dict[str, Any]:
    """The row of a task that kept raising."""
    return {"condition_id": item["condition_id"], "status": "failed", "error": error_text}


def record_attempt(attempts_dir: Path, condition_id: int) -> int:
    """Create the next ``<id>-<n>`` file (holding the worker marker); return ``n``."""
    for number in itertools.count(1):
        try:
            with open(attempts_dir / f"{condition_id}-{number}", "x") as attempt_file:
                attempt_file.write(os.environ.get(WORKER_MARKER_ENV, "unmarked"))
        except FileExistsError:
            continue
        return number
    raise AssertionError("unreachable")


def faulty_task(item: dict[str, Any], attempts_dir: Path, fail_once: frozenset[int],
                always_fail: frozenset[int],
                returns_failed: frozenset[int] = frozenset()) -> dict[str, Any]:
    """``quick_row``, raising on the first attempt for ``fail_once`` ids and on every attempt
    for ``always_fail`` ids, and returning status ``failed`` (no error: an outcome, like a
    solver that did not converge) for ``returns_failed`` ids; the attempt number goes into
    the row."""
    condition_id = item["condition_id"]
    attempt = record_attempt(attempts_dir, condition_id)
    if condition_id in always_fail or (condition_id in fail_once and attempt == 1):
        raise InjectedFaultError(f"injected fault, condition {condition_id}, attempt {attempt}")
    row = {**quick_row(item), "attempt": attempt}
    return {**row, "status": "failed"} if condition_id in returns_failed else row


def gated_task(item: dict[str, Any], gate: Path, open_below: int) -> dict[str, Any]:
    """``quick_row``; ids from ``open_below`` on wait until the file ``gate`` exists."""
    while item["condition_id"] >= open_below and not gate.exists():
        time.sleep(0.01)
    return quick_row(item)


def run_gated_map(work_dir: str, n_items: int, open_below: int) -> None:
    """Entry point of the driver subprocess that the SIGKILL test kills."""
    work = Path(work_dir)
    map_to_parquet(
        functools.partial(gated_task, gate=work / "gate", open_below=open_below),
        make_items(n_items), schema=SCHEMA, failure_row=failure_row,
        shard_dir=work / "shards", output_path=work / "labels.parquet", fingerprint="gated",
        settings=ComputeParams(n_workers=2, shard_size=2, retries=0), progress=False,
    )


def sha256_of(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


def stop_process_group(process: subprocess.Popen[bytes]) -> None:
    """SIGTERM the process group of ``process`` (started with a new session), wait for its
    leader, then SIGKILL whatever is left of the group."""
    with contextlib.suppress(ProcessLookupError):
        os.killpg(process.pid, signal.SIGTERM)
    with contextlib.suppress(subprocess.TimeoutExpired):
        process.wait(timeout=15)
    with contextlib.suppress(ProcessLookupError):
        os.killpg(process.pid, signal.SIGKILL)
    process.wait()


def subprocess_environment() -> dict[str, str]:
    """The environment of test subprocesses: this module importable, one OpenMP thread, no
    scheduler address inherited from the caller."""
    path = os.pathsep.join(filter(None, [str(TESTS_DIR), os.environ.get("PYTHONPATH")]))
    inherited = {key: value for key, value in os.environ.items()
                 if key != "DASK_SCHEDULER_ADDRESS"}
    return {**inherited, "PYTHONPATH": path, "OMP_NUM_THREADS": "1"}


@contextlib.contextmanager
def dask_cluster(log_dir: Path, env: dict[str, str], n_workers: int = 2) -> Iterator[str]:
    """A scheduler and ``n_workers`` single-threaded workers on 127.0.0.1, started with the
    ``dask scheduler`` / ``dask worker`` commands; yields the scheduler address once every
    worker is connected, and stops them all on exit."""
    address = f"tcp://127.0.0.1:{free_port()}"
    commands = [
        [DASK_COMMAND, "scheduler", "--host", "127.0.0.1", "--port", address.rsplit(":", 1)[1],
         "--no-dashboard"],
        *[[DASK_COMMAND, "worker", address, "--nthreads", "1", "--nworkers", "1",
           "--no-dashboard", "--name", f"test-worker-{i}",
           "--local-directory", str(log_dir / f"worker-{i}")] for i in range(n_workers)],
    ]
    processes: list[subprocess.Popen[bytes]] = []
    try:
        for number, command in enumerate(commands):
            with open(log_dir / f"process-{number}.log", "wb") as log:
                processes.append(subprocess.Popen(command, env=env, stdout=log,
                                                  stderr=subprocess.STDOUT,
                                                  start_new_session=True))
        with Client(address, timeout=STARTUP_DEADLINE_S) as client:
            client.wait_for_workers(n_workers, timeout=STARTUP_DEADLINE_S)
        yield address
    finally:
        for process in reversed(processes):
            stop_process_group(process)


@pytest.fixture(scope="module")
def cluster_address(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """A two-worker cluster whose workers mark the attempts they record as external."""
    env = {**subprocess_environment(), WORKER_MARKER_ENV: EXTERNAL_WORKER_MARKER}
    with dask_cluster(tmp_path_factory.mktemp("dask-cluster"), env) as address:
        yield address


def test_cluster_address_gives_the_local_cluster_file(
    cluster_address: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("DASK_SCHEDULER_ADDRESS", raising=False)  # the first run is local
    items = make_items(14)
    task = functools.partial(cpu_bound_task, iterations=500)
    common = {"schema": SYNTHETIC_SCHEMA, "failure_row": synthetic_failure_row,
              "fingerprint": "synthetic-500"}
    local = map_to_parquet(task, items, shard_dir=tmp_path / "local-shards",
                           output_path=tmp_path / "local.parquet",
                           settings=ComputeParams(n_workers=2, shard_size=5), **common)
    remote = map_to_parquet(task, items, shard_dir=tmp_path / "remote-shards",
                            output_path=tmp_path / "remote.parquet",
                            settings=ComputeParams(scheduler_address=cluster_address,
                                                   shard_size=3), **common)

    assert sha256_of(local.output_path) == sha256_of(remote.output_path)
    expected = [task(item) for item in items]  # chaotic: any numerical difference shows
    assert pq.read_table(remote.output_path).to_pylist() == expected
    assert remote.status_counts == local.status_counts
    assert sum(remote.status_counts.values()) == len(items)
    assert len(list((tmp_path / "remote-shards").glob("shard-*.parquet"))) == 5  # 14 rows / 3


def test_sigkill_then_rerun_gives_the_uninterrupted_file(cluster_address: str,
                                                         tmp_path: Path) -> None:
    n_items, open_below = 20, 6
    reference_dir = tmp_path / "reference"
    reference_dir.mkdir()
    (reference_dir / "gate").touch()
    reference = map_to_parquet(
        functools.partial(gated_task, gate=reference_dir / "gate", open_below=open_below),
        make_items(n_items), schema=SCHEMA, failure_row=failure_row,
        shard_dir=reference_dir / "shards", output_path=reference_dir / "labels.parquet",
        fingerprint="gated", settings=ComputeParams(scheduler_address=cluster_address),
        progress=False,
    )

    # The driver (and its LocalCluster) computes ids 0-5 and blocks on the others.
    work = tmp_path / "interrupted"
    work.mkdir()
    shard_dir = work / "shards"
    driver_log = open(work / "driver.log", "wb")  # noqa: SIM115 (closed in finally)
    driver = subprocess.Popen(
        [sys.executable, "-c", "import sys, test_compute; "
         "test_compute.run_gated_map(sys.argv[1], int(sys.argv[2]), int(sys.argv[3]))",
         str(work), str(n_items), str(open_below)],
        env=subprocess_environment(), stdout=driver_log, stderr=subprocess.STDOUT,
        start_new_session=True,
    )
    try:
        deadline = time.monotonic() + STARTUP_DEADLINE_S
        while len(list(shard_dir.glob("shard-*.parquet"))) < open_below // 2:
            assert driver.poll() is None, (work / "driver.log").read_text()
            assert time.monotonic() < deadline, "the driver wrote no shards"
            time.sleep(0.05)
        os.killpg(driver.pid, signal.SIGKILL)  # the driver and its LocalCluster workers
        driver.wait(timeout=30)
    finally:
        stop_process_group(driver)
        driver_log.close()
    assert not (work / "labels.parquet").exists()

    # Damage what a crash could: a torn last shard, a leftover temporary file.
    shards = sorted(shard_dir.glob("shard-*.parquet"))
    assert len(shards) == open_below // 2
    shards[-1].write_bytes(shards[-1].read_bytes()[:100])
    (shard_dir / ".tmp-shard-00000099.parquet").write_bytes(b"PAR1 torn")

    (work / "gate").touch()
    resumed = map_to_parquet(
        functools.partial(gated_task, gate=work / "gate", open_below=open_below),
        make_items(n_items), schema=SCHEMA, failure_row=failure_row,
        shard_dir=shard_dir, output_path=work / "labels.parquet", fingerprint="gated",
        settings=ComputeParams(scheduler_address=cluster_address, shard_size=4),
        progress=False,
    )

    assert resumed.n_resumed == open_below - 2  # the torn shard's two rows are recomputed
    assert sha256_of(resumed.output_path) == sha256_of(reference.output_path)
    ids = pq.read_table(resumed.output_path)["condition_id"].to_pylist()
    assert ids == list(range(n_items))
    assert not list(shard_dir.glob(".tmp-*"))


def test_faults_are_retried_and_permanent_ones_become_failed_rows(
    cluster_address: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("DASK_SCHEDULER_ADDRESS", cluster_address)
    attempts_dir = tmp_path / "attempts"
    attempts_dir.mkdir()
    task = functools.partial(faulty_task, attempts_dir=attempts_dir, fail_once=frozenset({2}),
                             always_fail=frozenset({5}), returns_failed=frozenset({6}))
    items = make_items(8)

    def run() -> Any:
        return map_to_parquet(task, items, schema=SCHEMA, failure_row=failure_row,
                              shard_dir=tmp_path / "shards",
                              output_path=tmp_path / "labels.parquet", fingerprint="faulty",
                              settings=ComputeParams(retries=2, shard_size=3))

    def attempts_of(condition_id: int) -> list[str]:
        return [path.read_text() for path in attempts_dir.glob(f"{condition_id}-*")]

    summary = run()
    rows = {row["condition_id"]: row for row in pq.read_table(summary.output_path).to_pylist()}
    assert rows[2] == {**quick_row(items[2]), "attempt": 2}
    assert rows[5]["status"] == "failed"
    assert "InjectedFaultError: injected fault, condition 5, attempt 3" in rows[5]["error"]
    assert "3 attempts" in rows[5]["error"]
    assert rows[6] == {**quick_row(items[6]), "status": "failed"}
    assert [len(attempts_of(i)) for i in range(8)] == [1, 1, 2, 1, 1, 3, 1, 1]
    markers = {path.read_text() for path in attempts_dir.iterdir()}
    assert markers == {EXTERNAL_WORKER_MARKER}  # it ran where DASK_SCHEDULER_ADDRESS points
    healthy = [quick_row(item)["status"] for item in items if item["condition_id"] not in (5, 6)]
    assert summary.status_counts == {
        "failed": 2, **{status: healthy.count(status) for status in set(healthy)}}

    # A rerun tries the task that raised again (three more attempts) and nothing else: the
    # failed outcome that the task returned itself (6) is final.
    again = run()
    assert (again.n_resumed, again.n_computed) == (7, 1)
    assert [len(attempts_of(i)) for i in range(8)] == [1, 1, 2, 1, 1, 6, 1, 1]
    assert again.status_counts == summary.status_counts


def test_shards_of_other_inputs_are_discarded_and_subsets_need_no_cluster(
    cluster_address: str, tmp_path: Path
) -> None:
    def run(items: list[dict[str, Any]], fingerprint: str, address: str) -> Any:
        return map_to_parquet(quick_row, items, schema=SCHEMA, failure_row=failure_row,
                              shard_dir=tmp_path / "shards",
                              output_path=tmp_path / "labels.parquet", fingerprint=fingerprint,
                              settings=ComputeParams(scheduler_address=address), progress=False)

    first = run(make_items(10), "params-a", cluster_address)
    assert (first.n_resumed, first.n_computed) == (0, 10)

    # Every row is done: no cluster is contacted (this address has none), a subset is cut.
    subset = run(make_items(4), "params-a", "tcp://127.0.0.1:9")
    assert (subset.n_resumed, subset.n_computed) == (4, 0)
    assert pq.read_table(subset.output_path).to_pylist() == [quick_row(i) for i in make_items(4)]

    changed = run(make_items(10), "params-b", cluster_address)
    assert (changed.n_resumed, changed.n_computed) == (0, 10)


def test_local_workers_keep_glibc_malloc_trimming_and_one_thread(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Dask's nanny would spawn them with MALLOC_TRIM_THRESHOLD_=65536 (IPOPT then faults
    its memory in again on every iteration), also when it restarts one; the worker
    environment keeps one thread, and the driver's environment is not given the value."""
    monkeypatch.delenv("MALLOC_TRIM_THRESHOLD_", raising=False)
    assert dask.config.get("distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_") == 65536
    with start_local_cluster(1) as cluster, Client(cluster) as client:
        environment = next(iter(client.run(lambda: dict(os.environ)).values()))
        client.restart()
        restarted = next(iter(client.run(lambda: dict(os.environ)).values()))
    assert "MALLOC_TRIM_THRESHOLD_" not in environment
    assert "MALLOC_TRIM_THRESHOLD_" not in restarted
    assert "MALLOC_TRIM_THRESHOLD_" not in os.environ
    assert {key: environment[key] for key in WORKER_ENVIRONMENT} == WORKER_ENVIRONMENT
    # the driver's configuration is left as it was
    assert dask.config.get("distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_") == 65536


def test_local_workers_run_dask_housekeeping_at_the_quiet_rates() -> None:
    """The LocalCluster's workers sample no task stacks and check memory and the event loop
    at the slower rates (their CPU goes to the tasks); the driver's configuration keeps
    Dask's defaults."""
    with start_local_cluster(1) as cluster, Client(cluster) as client:
        seen = next(iter(client.run(lambda dask_worker: (
            sorted(dask_worker.periodic_callbacks),
            {key: dask.config.get(key) for key in QUIET_HOUSEKEEPING})).values()))
    callbacks, config = seen
    assert "profile" not in callbacks and "heartbeat" in callbacks
    assert config == QUIET_HOUSEKEEPING
    assert dask.config.get("distributed.worker.profile.enabled") is True
    assert dask.config.get("distributed.admin.tick.interval") == "20ms"


def test_multithreaded_workers_are_rejected(tmp_path: Path) -> None:
    with (
        LocalCluster(n_workers=1, threads_per_worker=2, processes=False,
                     dashboard_address="127.0.0.1:0") as cluster,
        pytest.raises(RuntimeError, match="--nthreads 1"),
    ):
        map_to_parquet(quick_row, make_items(2), schema=SCHEMA, failure_row=failure_row,
                       shard_dir=tmp_path / "shards", output_path=tmp_path / "out.parquet",
                       fingerprint="x",
                       settings=ComputeParams(scheduler_address=cluster.scheduler_address))


@pytest.mark.parametrize(
    ("section", "bad_field"),
    [
        ({"n_workers": 0}, "n_workers"),
        ({"retries": -1}, "retries"),
        ({"shard_size": 0}, "shard_size"),
        ({"scheduler_address": ""}, "scheduler_address"),
        ({"n_worker": 2}, "n_worker"),
    ],
)
def test_compute_params_reject_bad_values(section: dict[str, Any], bad_field: str) -> None:
    with pytest.raises(ValidationError, match=bad_field):
        ComputeParams(**section)


def test_scheduler_address_prefers_params_over_the_environment(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.delenv("DASK_SCHEDULER_ADDRESS", raising=False)
    assert resolve_scheduler_address(ComputeParams()) is None
    monkeypatch.setenv("DASK_SCHEDULER_ADDRESS", "tcp://10.0.0.2:8786")
    assert resolve_scheduler_address(ComputeParams()) == "tcp://10.0.0.2:8786"
    params = ComputeParams(scheduler_address="tcp://10.0.0.1:8786")
    assert resolve_scheduler_address(params) == "tcp://10.0.0.1:8786"


def test_bad_items_and_rows_fail_before_or_at_the_first_row(tmp_path: Path,
                                                            cluster_address: str) -> None:
    common = {"schema": SCHEMA, "failure_row": failure_row, "fingerprint": "x",
              "shard_dir": tmp_path / "shards", "output_path": tmp_path / "out.parquet",
              "settings": ComputeParams(scheduler_address=cluster_address), "progress": False}
    with pytest.raises(ValueError, match="duplicate condition_id 1"):
        map_to_parquet(quick_row, [{"condition_id": 1}, {"condition_id": 1}], **common)
    with pytest.raises(ValueError, match="not in the schema"):
        map_to_parquet(lambda item: {**quick_row(item), "extra": 1}, make_items(1), **common)
    attempts_dir = tmp_path / "attempts"
    attempts_dir.mkdir()
    with pytest.raises(ValueError, match="error text in 'error'"):  # before any task runs
        map_to_parquet(functools.partial(faulty_task, attempts_dir=attempts_dir,
                                         fail_once=frozenset(), always_fail=frozenset({0})),
                       make_items(1), **{**common, "failure_row": lambda item, text: {
                           "condition_id": item["condition_id"], "status": "failed"}})
    assert not list(attempts_dir.iterdir())
    with pytest.raises(ValueError, match="integer 'condition_id'"):
        map_to_parquet(quick_row, make_items(1), **{
            **common, "schema": pa.schema([("condition_id", pa.string()),
                                           ("status", pa.string())])})


def test_a_failed_row_is_final_unless_it_carries_an_error_text(tmp_path: Path) -> None:
    """Null and empty error: an outcome, final. Error text: a task that raised, to retry,
    also when an earlier row of the same id was final (the latest row decides). Without an
    error column every failed row is retried."""
    shards = open_shard_directory(tmp_path / "with", SCHEMA, "x", 2)
    rows = [{"condition_id": 1, "status": "failed", "error": None},
            {"condition_id": 2, "status": "failed", "error": ""},
            {"condition_id": 3, "status": "failed", "error": "RuntimeError: boom"},
            {"condition_id": 4, "status": "stable", "error": None},
            {"condition_id": 4, "status": "failed", "error": "KilledWorker"},
            {"condition_id": 5, "status": "failed", "error": "RuntimeError: boom"},
            {"condition_id": 5, "status": "unstable", "error": None}]
    for row in rows:
        shards.add(row)
    shards.flush()
    assert shards.finished_statuses() == {1: "failed", 2: "failed", 5: "unstable"}

    plain = pa.schema([SCHEMA.field("condition_id"), SCHEMA.field("status")])
    shards = open_shard_directory(tmp_path / "without", plain, "x", 2)
    for row in ({"condition_id": 1, "status": "failed"}, {"condition_id": 2, "status": "stable"}):
        shards.add(row)
    shards.flush()
    assert shards.finished_statuses() == {2: "stable"}


def test_a_quota_stops_at_the_shortest_prefix_and_reruns_extend_it(cluster_address: str,
                                                                   tmp_path: Path) -> None:
    items = make_items(60)[::-1]  # run order is item order, not id order
    statuses = [quick_row(item)["status"] for item in items]
    fifth_unstable = [i for i, s in enumerate(statuses) if s == "unstable"][4]
    prefix = items[:fifth_unstable + 1]
    assert statuses[:fifth_unstable + 1].count("stable") >= 3  # so {stable: 3} is met first

    def run(quota: dict[str, int], address: str = cluster_address) -> Any:
        return map_to_parquet(quick_row, items, schema=SCHEMA, failure_row=failure_row,
                              shard_dir=tmp_path / "shards",
                              output_path=tmp_path / "labels.parquet", fingerprint="quota",
                              settings=ComputeParams(scheduler_address=address, shard_size=2),
                              progress=False, quota=Quota(quota))

    first = run({"stable": 3, "unstable": 5})
    assert first.stopped_by == "unstable"  # the fifth unstable row ended the prefix
    rows = pq.read_table(first.output_path).to_pylist()
    assert rows == sorted((quick_row(item) for item in prefix), key=lambda r: r["condition_id"])
    assert first.n_items == len(prefix) and first.n_resumed == 0
    assert len(prefix) <= first.n_computed < len(items)
    shard_ids = open_shard_directory(tmp_path / "shards", SCHEMA, "quota", 2).finished_statuses()
    assert len(shard_ids) == first.n_computed  # rows past the prefix are kept, not written
    first_bytes = sha256_of(first.output_path)

    # the same quota again: nothing runs (this address has no cluster), the same bytes
    again = run({"stable": 3, "unstable": 5}, "tcp://127.0.0.1:9")
    assert (again.n_computed, sha256_of(again.output_path)) == (0, first_bytes)

    # a larger quota resumes: the prefix grows, only what was missing runs
    tenth_unstable = [i for i, s in enumerate(statuses) if s == "unstable"][9]
    larger = run({"unstable": 10})
    assert larger.n_items == tenth_unstable + 1
    in_larger = {item["condition_id"] for item in items[:tenth_unstable + 1]}
    assert larger.n_resumed == len(in_larger & shard_ids.keys())  # resumed rows it writes
    assert larger.n_computed <= len(items) - first.n_computed
    assert [r["condition_id"] for r in pq.read_table(larger.output_path).to_pylist()] == \
        sorted(item["condition_id"] for item in items[:tenth_unstable + 1])

    # a quota the items cannot meet: all of them
    everything = run({"unstable": 1000})
    assert everything.n_items == len(items)
    assert everything.status_counts == {s: statuses.count(s) for s in set(statuses)}


@pytest.mark.parametrize("quota", [{}, {"stable": 0}])
def test_an_empty_or_zero_quota_is_rejected_before_work(tmp_path: Path,
                                                        quota: dict[str, int]) -> None:
    with pytest.raises(ValueError, match="quota"):
        map_to_parquet(quick_row, make_items(3), schema=SCHEMA, failure_row=failure_row,
                       shard_dir=tmp_path / "shards", output_path=tmp_path / "out.parquet",
                       fingerprint="q", settings=ComputeParams(scheduler_address="tcp://127.0.0.1:9"),
                       progress=False, quota=Quota(quota))
    assert not (tmp_path / "shards").exists()


def test_the_prefix_grows_only_through_known_rows_and_projects_its_length() -> None:
    prefix = _Prefix(list(range(10)), Quota({"b": 2}))
    assert (prefix.length, prefix.projected_length(), prefix.complete) == (0, 10, False)
    prefix.add({1: "b", 2: "a"})          # row 0 unknown: nothing counts yet
    assert prefix.length == 0 and prefix.stopped_by is None
    prefix.add({0: "a"})                   # rows 0-2 known: one "b" in 3 rows
    assert (prefix.length, prefix.projected_length()) == (3, 6)  # 3 rows x 2/1
    prefix.add({4: "b", 3: "a", 5: "b"})   # the second "b" is row 4: stop there
    assert (prefix.length, prefix.complete, prefix.stopped_by) == (5, True, "b")
    assert prefix.ids == [0, 1, 2, 3, 4]   # row 5 is known but past the prefix
    unmet = _Prefix([7, 8], Quota({"b": 5}))
    unmet.add({7: "b", 8: "a"})
    assert (unmet.complete, unmet.stopped_by, unmet.ids) == (True, None, [7, 8])
    assert _Prefix([7, 8], None).ids == [7, 8]


def deep_unstable(row: dict[str, Any]) -> str | None:
    """A quota class from two columns: stable rows, and unstable rows with value < -0.5
    (the other unstable rows count for no class)."""
    if row["status"] == "stable":
        return "stable"
    return "deep" if row["status"] == "unstable" and row["value"] < -0.5 else None


def test_a_quota_counts_classes_read_from_other_columns_also_on_resume(
        cluster_address: str, tmp_path: Path) -> None:
    items = make_items(80)
    rows = [quick_row(item) for item in items]
    classes = [deep_unstable(row) for row in rows]
    end = [i for i, c in enumerate(classes) if c == "deep"][5]  # the sixth counted row
    assert classes[:end + 1].count("stable") >= 4 and None in classes[:end + 1]
    quota = Quota({"stable": 4, "deep": 6}, columns=("status", "value"),
                  classify=deep_unstable)

    def run(address: str) -> Any:
        return map_to_parquet(quick_row, items, schema=SCHEMA, failure_row=failure_row,
                              shard_dir=tmp_path / "shards",
                              output_path=tmp_path / "out.parquet", fingerprint="classes",
                              settings=ComputeParams(scheduler_address=address, shard_size=2),
                              progress=False, quota=quota)

    first = run(cluster_address)
    assert (first.n_items, first.stopped_by) == (end + 1, "deep")
    # resumed from the shards alone (no cluster at this address): the classes are read back
    again = run("tcp://127.0.0.1:9")
    assert (again.n_items, again.n_computed, again.stopped_by) == (end + 1, 0, "deep")
