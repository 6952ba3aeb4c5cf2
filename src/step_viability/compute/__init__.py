"""Distributed, resumable execution of per-condition tasks on Dask (see ``docs/compute.md``).

``map_to_parquet`` is the entry point; ``ComputeParams`` is the ``compute:`` section of
params.yaml; ``fingerprint_of`` names the inputs that give result rows their meaning.
"""

from step_viability.compute.executor import (
    MapSummary,
    check_workers,
    condition_id_of,
    dask_client,
    map_to_parquet,
    resolve_scheduler_address,
    start_local_cluster,
)
from step_viability.compute.params import ComputeParams
from step_viability.compute.shards import fingerprint_of

__all__ = [
    "ComputeParams",
    "MapSummary",
    "check_workers",
    "condition_id_of",
    "dask_client",
    "fingerprint_of",
    "map_to_parquet",
    "resolve_scheduler_address",
    "start_local_cluster",
]
