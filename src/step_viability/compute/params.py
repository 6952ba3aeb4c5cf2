"""The ``compute:`` section of params.yaml: how the executor runs its tasks."""

from __future__ import annotations

import os

from pydantic import Field

from step_viability.section import ParamsSection


def _available_cpus() -> int:
    """CPUs this process may run on (honours taskset/cgroup affinity), at least 1."""
    return max(1, len(os.sched_getaffinity(0)))


class ComputeParams(ParamsSection):
    """Executor settings, validated before any task starts.

    ``n_workers`` sizes the default ``LocalCluster`` (single-threaded worker processes);
    it is ignored when a scheduler address is given. ``scheduler_address`` (for example
    ``tcp://10.0.0.5:8786``) selects an existing Dask cluster; when it is absent the
    ``DASK_SCHEDULER_ADDRESS`` environment variable is consulted. ``retries`` is the number
    of extra attempts Dask makes for a task that raises; ``shard_size`` is the number of
    result rows per shard file, i.e. the most work an interruption can lose.
    """

    n_workers: int = Field(default_factory=_available_cpus, ge=1)
    scheduler_address: str | None = Field(default=None, min_length=1)
    retries: int = Field(default=2, ge=0)
    shard_size: int = Field(default=64, ge=1)
