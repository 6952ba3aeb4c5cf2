"""A synthetic, CPU-bound, deterministic task with the interface of a labelling task.

For measuring the executor itself (``benchmarks/label_throughput.py``), checking that a
cluster works before a long run, and the tests. It follows the conventions of a task
module: a task function, ``RESULT_SCHEMA`` and ``failure_row``; and it shows the
per-process cache pattern: ``_mixing_matrix`` is built once per worker process.
"""

from __future__ import annotations

import functools
from typing import Any

import numpy as np
import pyarrow as pa

from step_viability.compute.executor import condition_id_of

MATRIX_SIZE = 32
# About 0.2 s of one core per task on the 2-core development machine.
DEFAULT_ITERATIONS = 150_000

RESULT_SCHEMA = pa.schema(
    [
        pa.field("condition_id", pa.int64(), nullable=False),
        pa.field("status", pa.string(), nullable=False),
        pa.field("score", pa.float64()),
        pa.field("error", pa.string()),
    ]
)


@functools.lru_cache(maxsize=4)
def _mixing_matrix(size: int) -> np.ndarray:
    """A fixed orthogonal matrix (seed 0): the stand-in for an expensive per-process object
    such as a compiled solver. Cached, so each worker process builds it once."""
    q, _ = np.linalg.qr(np.random.default_rng(0).standard_normal((size, size)))
    return q


def cpu_bound_task(item: Any, iterations: int = DEFAULT_ITERATIONS) -> dict[str, Any]:
    """Iterate the chaotic map ``x <- sin(2 Q x)`` from a state seeded by the item's
    ``condition_id``; status ``stable`` when the final state sums to a positive number,
    else ``unstable``. Chaotic, so a sharp test of determinism: bit-identical in every
    process of one machine (single-threaded BLAS)."""
    condition_id = condition_id_of(item)
    matrix = 2.0 * _mixing_matrix(MATRIX_SIZE)
    state = np.random.default_rng(condition_id).standard_normal(MATRIX_SIZE)
    for _ in range(iterations):
        state = np.sin(matrix @ state)
    score = float(state.sum())
    return {
        "condition_id": condition_id,
        "status": "stable" if score > 0 else "unstable",
        "score": score,
        "error": None,
    }


def failure_row(item: Any, error_text: str) -> dict[str, Any]:
    """The row of an item whose task kept raising."""
    return {"condition_id": condition_id_of(item), "status": "failed", "score": None,
            "error": error_text}
