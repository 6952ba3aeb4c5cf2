"""CPU that Dask's housekeeping takes from the labelling: the executor's quiet rates against
Dask's defaults, side by side.

    python benchmarks/dask_housekeeping.py --n 58 --rounds 2 --json PATH

Each arm starts a LocalCluster of two workers (``start_local_cluster``; the default arm with
``QUIET_HOUSEKEEPING`` emptied), warms it up with one label per worker, then labels ``--n``
uniform pool conditions with the real labelling task (the search of ``--params``, with its
warm-start library when it uses one). It reports the workers' CPU time outside their tasks
(process CPU minus the task threads' own CPU, as a fraction of the process CPU) and the
driver's CPU per second of wall time. The arms alternate for ``--rounds`` rounds, so a drift
of the shared host hits both. The IPOPT iterations are the same in every run.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path
from typing import Any
from unittest import mock

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import psutil  # noqa: E402
from distributed import Client  # noqa: E402

from step_viability.compute import executor  # noqa: E402
from step_viability.config import load_params  # noqa: E402
from step_viability.dataset.labelling import condition_item, label_condition, library_reference  # noqa: E402
from step_viability.dataset.pool import build_pool, pool_states  # noqa: E402
from step_viability.robot.model import build_model  # noqa: E402
from step_viability.workspace import write_json  # noqa: E402


def timed_label(item: dict[str, Any], settings_json: str,
                library: tuple[str, str] | None) -> tuple[float, int]:
    """The label task, and the CPU time of the thread that ran it."""
    start = time.thread_time()
    row = label_condition(item, settings_json=settings_json, library=library)
    return time.thread_time() - start, int(row["iterations"] or 0)


def run_arm(items: list[dict[str, Any]], settings_json: str,
            library: tuple[str, str] | None, quiet: bool) -> dict[str, Any]:
    rates = executor.QUIET_HOUSEKEEPING if quiet else {}
    with (mock.patch.object(executor, "QUIET_HOUSEKEEPING", rates),
          executor.start_local_cluster(2) as cluster, Client(cluster) as client):
        def label(batch: list[dict[str, Any]]) -> list[tuple[float, int]]:
            return client.gather(client.map(timed_label, batch, settings_json=settings_json,
                                            library=library, pure=False))
        label(items[:2])
        me = psutil.Process()

        def cpu() -> dict[int, float]:
            return {p.pid: sum(p.cpu_times()[:2]) for p in [me, *me.children(recursive=True)]}
        before, start = cpu(), time.perf_counter()
        results = label(items[2:])
        after, wall = cpu(), time.perf_counter() - start
    workers = sum(after[pid] - before.get(pid, 0.0) for pid in after if pid != me.pid)
    in_tasks = sum(seconds for seconds, _ in results)
    return {"quiet": quiet, "wall_s": wall, "iterations": sum(i for _, i in results),
            "worker_cpu_s": workers, "task_cpu_s": in_tasks,
            "worker_cpu_outside_tasks": (workers - in_tasks) / workers,
            "driver_cpu_per_s": (after[me.pid] - before[me.pid]) / wall,
            "load_average_1min": os.getloadavg()[0]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=58, help="conditions per arm (plus 2 warm-up)")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--seed", type=int, default=5)
    parser.add_argument("--params", type=Path, default=Path("params.yaml"))
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    params = load_params(args.params)
    library = library_reference(params.psv, params.layout(Path(".")).plan_library)
    pool, _ = build_pool(params.dataset.grid, params.dataset.filters, params.psv, build_model())
    rows = np.sort(np.random.default_rng(args.seed).choice(len(pool), args.n + 2, replace=False))
    taken = pool.take(rows)
    items = [condition_item(i, s) for i, s in zip(taken["condition_id"].to_numpy(),
                                                  pool_states(taken), strict=True)]
    runs = [run_arm(items, params.psv.model_dump_json(), library, quiet)
            for _ in range(args.rounds) for quiet in (False, True)]
    for run in runs:
        print(f"{'quiet' if run['quiet'] else 'Dask defaults':>13}: workers "
              f"{run['worker_cpu_outside_tasks']:.2%} of their CPU outside tasks, driver "
              f"{run['driver_cpu_per_s']:.2%} of a core, {run['wall_s']:.1f} s, "
              f"{run['iterations']} iterations, load {run['load_average_1min']:.2f}")
    if args.json:
        write_json({"n": args.n, "seed": args.seed, "runs": runs}, args.json, sort_keys=False)


if __name__ == "__main__":
    main()
