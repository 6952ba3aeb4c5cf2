"""Seeded, stratified round-robin selection: the labelled subset and the balanced steps.

A selection of ``n`` rows is allocated over strata level by level. At each level the
quota of a group is split equally among its sub-groups (water filling: a sub-group smaller
than its share gives all its rows and the rest is shared among the others; the remainder
of an uneven split goes to sub-groups in a seeded random order); at the last level rows are
drawn uniformly without replacement. Taking one row per cell in turn ("round-robin over
cells") gives exactly these quotas. The selection is a function of the seed, the strata and
the row order; callers pass tables sorted by ``condition_id``, so it is reproducible.

Two kinds of strata are used (docs/dataset.md):

* **coverage cells** — the ten initial-state variables each cut into ``bins`` equal-width
  bins over the pool's range; a cell is a combination of bins. Equal shares over cells
  spread a selection over the variable space instead of following the pool's density.
* **border bins** — equal-width bins of a label-free pool quantity (``dataset.label_sampling``;
  by default the initial CoM vertical velocity over [−0.6, −0.2] m/s, or e.g. the capture
  ratio d_cp/d_N): equal shares over them put as many labels in each band.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def equal_width_bins(values: np.ndarray, lows: np.ndarray, highs: np.ndarray,
                     bins: int) -> np.ndarray:
    """Bin index (0..bins−1) of every value of ``values`` (n, k), each column cut into
    ``bins`` equal-width bins over [lows[j], highs[j]]; values outside are clipped."""
    values = np.atleast_2d(np.asarray(values, dtype=float))
    span = np.where(highs > lows, highs - lows, 1.0)
    index = np.floor((values - lows) / span * bins + 1e-9).astype(np.int64)
    return np.clip(index, 0, bins - 1)


def cell_keys(bin_index: np.ndarray, bins: int) -> np.ndarray:
    """One integer per row for the combination of its per-column bins (n, k) -> (n,)."""
    weights = bins ** np.arange(bin_index.shape[1], dtype=np.int64)
    return bin_index @ weights


def _water_fill(sizes: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """Quotas (≤ sizes, summing to min(n, sizes.sum())) as equal as the sizes allow; the
    remainder of an uneven split goes to groups in a seeded random order."""
    quotas = np.zeros(len(sizes), dtype=np.int64)
    remaining = min(int(n), int(sizes.sum()))
    open_groups = np.flatnonzero(sizes > 0)
    while remaining > 0 and len(open_groups):
        share, extra = divmod(remaining, len(open_groups))
        room = sizes[open_groups] - quotas[open_groups]
        if share == 0:
            lucky = rng.permutation(open_groups)[:extra]
            quotas[lucky] += 1
            break
        give = np.minimum(room, share)
        quotas[open_groups] += give
        remaining -= int(give.sum())
        open_groups = open_groups[quotas[open_groups] < sizes[open_groups]]
    return quotas


def stratified_round_robin(strata: Sequence[np.ndarray], n: int, seed: int) -> np.ndarray:
    """Indices (sorted) of ``min(n, rows)`` rows spread equally over nested strata.

    ``strata`` holds one integer key per row for each level, outermost first (e.g. border
    bin, then coverage cell). Deterministic for a seed and a row order; the count taken
    from each stratum does not depend on the row order.
    """
    if n < 0:
        raise ValueError(f"n must be >= 0, got {n}")
    if not strata:
        raise ValueError("need at least one level of strata")
    n_rows = len(strata[0])
    if any(len(level) != n_rows for level in strata):
        raise ValueError("every level of strata needs one key per row")
    rng = np.random.default_rng(seed)
    keys = np.column_stack([np.asarray(level, dtype=np.int64) for level in strata])
    chosen: list[np.ndarray] = []

    def allocate(rows: np.ndarray, quota: int, level: int) -> None:
        if quota == 0:
            return
        if level == keys.shape[1]:
            chosen.append(rng.choice(rows, size=quota, replace=False))
            return
        groups, inverse = np.unique(keys[rows, level], return_inverse=True)
        members = [rows[inverse == g] for g in range(len(groups))]
        quotas = _water_fill(np.array([len(m) for m in members]), quota, rng)
        for group_rows, group_quota in zip(members, quotas, strict=True):
            allocate(group_rows, int(group_quota), level + 1)

    allocate(np.arange(n_rows), min(n, n_rows), 0)
    return np.sort(np.concatenate(chosen)) if chosen else np.zeros(0, dtype=np.int64)
