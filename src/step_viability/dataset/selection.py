"""Which pool conditions get labelled, and which labelled steps make the balanced table.

Both choices are :func:`~step_viability.dataset.sampling.stratified_round_robin` draws seeded
by ``dataset.seed``, over coverage cells of the ten initial-state variables, whose bins span
the pool's range of each variable (so the cells are the same for every stage):

* :func:`label_subset` — ``n_label`` conditions drawn uniformly from the pool (the default:
  the labelled sample's stable fraction then estimates the pool's), or, with
  ``dataset.label_sampling.method: border``, equal shares over the border bins of a
  label-free quantity of S1 (the initial CoM vertical velocity by default), then equal
  shares over coverage cells. ``n_label: null`` labels the whole pool;
  :func:`label_sample_size` sizes a uniform sample that can give ``n_per_class`` per class.
* :func:`balanced_selection` — ``n_per_class`` stable and as many unstable labelled steps
  (fewer when a class is short: both take the minority count), equal shares over coverage
  cells within each class; failed rows never enter.

:func:`coverage_report` compares a selection with the pool variable by variable.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pyarrow as pa

from step_viability.dataset.sampling import cell_keys, equal_width_bins, stratified_round_robin
from step_viability.dataset.schema import INITIAL_STATE_COLUMNS
from step_viability.stats import clopper_pearson

COVERAGE_HISTOGRAM_BINS = 10
STABLE, UNSTABLE = 1, 0


@dataclass(frozen=True)
class CoverageGrid:
    """The coverage cells: ``bins`` equal-width bins per state variable over the pool's
    [min, max] of that variable."""

    lows: np.ndarray
    highs: np.ndarray
    bins: int

    @classmethod
    def of_pool(cls, pool: pa.Table, bins: int) -> CoverageGrid:
        """The cells spanning ``pool``'s initial states."""
        states = _states(pool)
        return cls(lows=states.min(axis=0), highs=states.max(axis=0), bins=bins)

    def cells(self, table: pa.Table) -> np.ndarray:
        """The cell key of every row of ``table`` (a table with the S1 columns)."""
        return cell_keys(equal_width_bins(_states(table), self.lows, self.highs, self.bins),
                         self.bins)


def _states(table: pa.Table) -> np.ndarray:
    return np.column_stack([table[name].to_numpy() for name in INITIAL_STATE_COLUMNS])


def border_bins(values: np.ndarray, value_range: tuple[float, float], bins: int) -> np.ndarray:
    """Equal-width bin (0..bins−1) of each value over ``value_range``; −1 outside it."""
    lo, hi = value_range
    inside = (values >= lo) & (values <= hi)
    index = equal_width_bins(values[:, None], np.array([lo]), np.array([hi]), bins)[:, 0]
    return np.where(inside, index, -1)


LIBRARY_STREAM = 1  # the library's draw: default_rng([seed, 1]), beside the sample's


def label_subset(pool: pa.Table, n_label: int | None, method: str, variable: str,
                 value_range: tuple[float, float], bins: int, coverage: CoverageGrid,
                 seed: int) -> np.ndarray:
    """The condition ids to label: the whole pool when ``n_label`` is None (sorted); else,
    with ``method`` ``"uniform"``, the first ``n_label`` rows of a seeded permutation in the
    order of the draw (a uniform draw without replacement, nested: a larger ``n_label``
    contains a smaller one's, and every prefix is itself a uniform draw, so a sequential
    stop can label them in this order); with ``"border"``, ``n_label`` (at most the rows with
    ``variable`` inside ``value_range``) spread equally over ``bins`` bins of ``variable``
    and, inside each, over coverage cells (sorted)."""
    ids = pool["condition_id"].to_numpy()
    if n_label is None:
        return np.sort(ids)
    if method == "uniform":
        # the first n_label of one seeded permutation: a larger n_label keeps every
        # condition of a smaller one (and its labelled shards)
        return ids[np.random.default_rng(seed).permutation(len(ids))[:n_label]]
    if method != "border":
        raise ValueError(f"unknown label sampling method {method!r}: use uniform or border")
    border = border_bins(pool[variable].to_numpy(), value_range, bins)
    inside = np.flatnonzero(border >= 0)
    picked = stratified_round_robin([border[inside], coverage.cells(pool.take(inside))],
                                    n_label, seed)
    return np.sort(ids[inside[picked]])


def library_subset(pool: pa.Table, n_library: int | None, seed: int) -> np.ndarray:
    """The condition ids of the warm-start library, sorted: a uniform draw of ``n_library``
    pool rows (``psv.warm_start_library``; all rows if there are fewer), from its own random
    stream of ``seed`` (independent of the label sample's). None draws nothing."""
    ids = pool["condition_id"].to_numpy()
    if n_library is None:
        return np.array([], dtype=np.int64)
    rng = np.random.default_rng([seed, LIBRARY_STREAM])
    return np.sort(rng.choice(ids, size=min(n_library, len(ids)), replace=False)).astype(
        np.int64)


def label_sample_size(n_per_class: int, counts: Mapping[str, int], margin: float = 1.1,
                      round_to: int = 100) -> int:
    """The size of a uniform sample of the pool from which both classes can give
    ``n_per_class`` steps, sized from a calibration sample's ``counts`` (``stable``,
    ``unstable``, ``failed``, and optionally ``not_balanced``: decided rows that neither class
    takes, such as the unstable rows of causes left out of the balanced set; e.g. the quick
    profile's uniform labels):

        n = ⌈ n_per_class · margin / (q_lo · (1 − f_hi)) ⌉, rounded up to ``round_to``,

    with q_lo the lower end of the exact 95% interval of the minority class's share of the
    decided rows, and f_hi the upper end of that of the failed rows' share of all rows. The
    ``margin`` leaves the coverage selection a choice and absorbs a pool whose fraction sits
    below the calibration interval."""
    decided = counts["stable"] + counts["unstable"] + counts.get("not_balanced", 0)
    minority = min(counts["stable"], counts["unstable"])
    q_low = clopper_pearson(minority, decided)[0]
    f_high = clopper_pearson(counts["failed"], decided + counts["failed"])[1]
    if not q_low or f_high is None:
        raise ValueError(f"the calibration sample {dict(counts)} cannot size a sample: it "
                         "needs rows of both classes")
    n = math.ceil(n_per_class * margin / (q_low * (1 - f_high)))
    return -(-n // round_to) * round_to


def label_budget_size(budget_s: float, n_workers: int, mean_label_s: float,
                      round_to: int = 100) -> int:
    """How many labels a time budget buys: ``budget_s`` of wall time on ``n_workers``
    single-threaded workers at ``mean_label_s`` of solver time per label (measured, e.g. the
    quick profile's ``solver_time.json``),

        n = ⌊ budget_s · n_workers / mean_label_s ⌋, rounded down to ``round_to``."""
    if budget_s <= 0 or n_workers < 1 or mean_label_s <= 0:
        raise ValueError(f"a label budget needs budget_s > 0, n_workers >= 1 and "
                         f"mean_label_s > 0, got {budget_s}, {n_workers}, {mean_label_s}")
    return int(budget_s * n_workers / mean_label_s) // round_to * round_to


@dataclass(frozen=True)
class BalancedSelection:
    """The condition ids of the balanced table and how they were reached."""

    condition_ids: np.ndarray
    n_per_class_requested: int
    n_per_class: int
    available: dict[str, int]
    unstable_causes: tuple[str, ...] = ()
    left_out: dict[str, int] = field(default_factory=dict)  # unstable rows per other cause

    @property
    def short(self) -> bool:
        """True when the labelled sample had fewer than ``n_per_class_requested`` of a class."""
        return self.n_per_class < self.n_per_class_requested


def balanced_selection(labels: pa.Table, n_per_class: int, coverage: CoverageGrid,
                       seed: int, unstable_causes: Sequence[str]) -> BalancedSelection:
    """Equal numbers of stable and unstable rows of ``labels`` (``label`` 1 / 0; failed rows,
    whose label is null, are left out), ``n_per_class`` each or the minority count when a
    class has fewer, spread over coverage cells within each class. Unstable rows count only
    when their ``cause`` is one of ``unstable_causes`` (``dataset.balance``); the others
    are counted per cause in ``left_out``."""
    label = labels["label"].to_numpy(zero_copy_only=False)
    label = np.where(labels["label"].is_null().to_numpy(zero_copy_only=False), -1, label)
    cause = np.array(labels["cause"].to_pylist(), dtype=object)
    left_out = {str(c): int(((label == UNSTABLE) & (cause == c)).sum())
                for c in sorted(set(cause[label == UNSTABLE]) - set(unstable_causes),
                                key=str)}
    label = np.where((label == UNSTABLE) & ~np.isin(cause, list(unstable_causes)), -1, label)
    ids = labels["condition_id"].to_numpy()
    cells = coverage.cells(labels)
    available = {"stable": int((label == STABLE).sum()), "unstable": int((label == UNSTABLE).sum())}
    n = min(n_per_class, *available.values())
    if n == 0:
        empty = min(available, key=available.get)
        raise ValueError(
            f"no balanced table: the labelled sample has no {empty} rows "
            f"({available['stable']} stable, {available['unstable']} unstable of the causes "
            f"{', '.join(unstable_causes)}; {left_out or 'none'} left out): raise the "
            "profile's n_label or add causes to dataset.balance.unstable_causes")
    chosen = []
    for offset, value in enumerate((STABLE, UNSTABLE)):
        rows = np.flatnonzero(label == value)
        chosen.append(rows[stratified_round_robin([cells[rows]], n, seed + offset)])
    return BalancedSelection(condition_ids=np.sort(ids[np.concatenate(chosen)]),
                             n_per_class_requested=n_per_class, n_per_class=n,
                             available=available, unstable_causes=tuple(unstable_causes),
                             left_out=left_out)


def coverage_report(selection: pa.Table, pool: pa.Table,
                    columns: tuple[str, ...]) -> dict[str, dict[str, Any]]:
    """Per variable: the pool's and the selection's range, the share of the pool's distinct
    grid values present in the selection (state variables only), the share of the
    pool-occupied histogram bins (``COVERAGE_HISTOGRAM_BINS`` over the pool's range) that
    the selection occupies, and the total-variation distance between the two histograms
    (0: same marginal)."""
    report = {}
    for name in columns:
        pool_values = pool[name].to_numpy()
        values = selection[name].to_numpy()
        lo, hi = float(pool_values.min()), float(pool_values.max())
        edges = np.linspace(lo, hi, COVERAGE_HISTOGRAM_BINS + 1) if hi > lo else [lo, lo + 1]
        pool_hist = np.histogram(pool_values, bins=edges)[0]
        hist = np.histogram(values, bins=edges)[0]
        lattice = name in INITIAL_STATE_COLUMNS  # grid values; other columns are continuous
        pool_levels = np.unique(np.round(pool_values, 9))
        levels = np.unique(np.round(values, 9))
        report[name] = {
            "pool_range": [lo, hi],
            "selection_range": [float(values.min()), float(values.max())] if len(values)
            else None,
            "grid_values_covered": float(np.isin(pool_levels, levels).mean()) if lattice
            else None,
            "n_grid_values_pool": int(len(pool_levels)) if lattice else None,
            "bins_covered": float((hist[pool_hist > 0] > 0).mean()),
            "tv_distance": float(0.5 * np.abs(hist / max(hist.sum(), 1)
                                              - pool_hist / pool_hist.sum()).sum()),
        }
    return report
