"""Distributed, resumable execution of per-condition tasks on Dask (see ``docs/compute.md``):
``executor.map_to_parquet`` is the entry point, ``params.ComputeParams`` the ``compute:``
section of params.yaml, ``shards.fingerprint_of`` names the inputs that give result rows
their meaning. Import the modules themselves: this file imports nothing, so reading the
parameters does not load Dask."""
