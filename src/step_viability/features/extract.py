"""Feature extraction: a plan (which feature on which series, under which column name) run over
equal-length steps or ragged ones.

Every feature is called once per batch of series of one length: for a single step, once over its
``n_series`` series; for ragged steps, once per distinct length over every series of that length.

NaN policy (see docs/features.md): a feature is NaN where its formula is undefined for the series
(each function's docstring says when); an empty series or one with a non-finite sample gives NaN
for every feature. ``not_computed`` lists the steps concerned.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from step_viability.features.params import FeatureConfigError, FeaturesParams, feature_labels
from step_viability.features.registry import BoundFeature, bind_feature

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]


def column_name(series: str, label: str) -> str:
    return f"{series}__{label}"


@dataclass(frozen=True, eq=False)
class FeatureTask:
    """One feature, computed on the series flagged in ``on_series`` (``None``: all of them)."""

    label: str
    feature: BoundFeature
    on_series: npt.NDArray[np.bool_] | None = None


@dataclass(frozen=True, eq=False)
class ExtractionPlan:
    """Features to compute on ``series`` and the output ``columns``; column ``<series>__<label>``
    is cell ``(series, task)`` of the ``(n_series, n_tasks)`` grid, read in ``column_cells``
    order (``None``: the whole grid, series-major)."""

    series: tuple[str, ...]
    tasks: tuple[FeatureTask, ...]
    columns: tuple[str, ...]
    column_cells: IntArray | None = None

    def select(self, columns: Sequence[str]) -> ExtractionPlan:
        """A plan computing only ``columns`` (in that order), each feature only on the series
        that one of them needs."""
        if self.column_cells is not None:
            raise ValueError("select from a whole-grid plan, such as a family's")
        unknown = [c for c in columns if c not in self.columns]
        if unknown:
            raise FeatureConfigError(
                f"unknown columns {unknown}; available columns: {', '.join(self.columns)}"
            )
        cells = np.array([self.columns.index(c) for c in columns], dtype=np.int64)
        wanted = np.zeros((len(self.series), len(self.tasks)), dtype=bool)
        wanted.flat[cells] = True
        kept = np.flatnonzero(wanted.any(axis=0))
        tasks = tuple(
            FeatureTask(self.tasks[j].label, self.tasks[j].feature, wanted[:, j]) for j in kept
        )
        series_of, task_of = np.divmod(cells, len(self.tasks))
        new_cells = series_of * len(kept) + np.searchsorted(kept, task_of)
        return ExtractionPlan(self.series, tasks, tuple(columns), new_cells)


def plan_family(config: FeaturesParams, family: str) -> ExtractionPlan:
    """The plan of one family of ``config``: every feature on every series, series-major."""
    entries = config.family(family)
    labels = feature_labels(entries, family)
    tasks = tuple(
        FeatureTask(label, bind_feature(entry.name, entry.params))
        for label, entry in zip(labels, entries, strict=True)
    )
    columns = tuple(column_name(s, label) for s in config.series for label in labels)
    return ExtractionPlan(tuple(config.series), tasks, columns)


def _fill(
    plan: ExtractionPlan,
    grid: FloatArray,
    rows: FloatArray,
    cells: IntArray | slice,
    row_series: IntArray,
) -> None:
    """Compute every task on ``rows`` (series of one length) into ``grid``, which has a row per
    step and series (``step * n_series + series``) and a column per task: ``rows[i]`` fills grid
    row ``cells[i]`` and is a series ``row_series[i]``. Rows with a non-finite sample stay NaN."""
    usable = np.isfinite(rows).all(axis=1)
    if not usable.all():
        cells = np.arange(grid.shape[0])[cells][usable]
        rows, row_series = rows[usable], row_series[usable]
    for j, task in enumerate(plan.tasks):
        if task.on_series is None:
            grid[cells, j] = task.feature(rows)
            continue
        take = task.on_series[row_series]
        if take.any():
            grid[np.arange(grid.shape[0])[cells][take], j] = task.feature(rows[take])


def _columns(plan: ExtractionPlan, grid: FloatArray, n_steps: int) -> FloatArray:
    flat = grid.reshape(n_steps, -1)
    return flat if plan.column_cells is None else flat[:, plan.column_cells]


def _grid(plan: ExtractionPlan, n_steps: int) -> FloatArray:
    return np.full((n_steps * len(plan.series), len(plan.tasks)), np.nan)


def extract(plan: ExtractionPlan, steps: FloatArray) -> FloatArray:
    """Features of equal-length steps: ``steps`` is ``(n_steps, n_series, N)`` with the series
    in ``plan.series`` order (``(n_series, N)`` for one step); returns ``(n_steps, n_columns)``."""
    steps = np.asarray(steps, dtype=np.float64)
    if steps.ndim == 2:
        steps = steps[np.newaxis]
    n_steps, n_series, n_samples = steps.shape
    if n_series != len(plan.series):
        raise ValueError(f"expected {len(plan.series)} series {plan.series}, got {n_series}")
    grid = _grid(plan, n_steps)
    if n_samples > 0:
        rows = np.ascontiguousarray(steps.reshape(-1, n_samples))
        _fill(plan, grid, rows, slice(None), np.tile(np.arange(n_series), n_steps))
    return _columns(plan, grid, n_steps)


@dataclass(frozen=True, eq=False)
class RaggedSeries:
    """One series of every step, concatenated: step ``s`` is ``values[offsets[s]:offsets[s+1]]``
    (the layout of an Arrow list column)."""

    values: FloatArray
    offsets: IntArray

    @classmethod
    def from_arrays(cls, arrays: Sequence[npt.ArrayLike]) -> RaggedSeries:
        parts = [np.asarray(a, dtype=np.float64).ravel() for a in arrays]
        offsets = np.zeros(len(parts) + 1, dtype=np.int64)
        np.cumsum([p.size for p in parts], out=offsets[1:])
        values = np.concatenate(parts) if parts else np.empty(0)
        return cls(values, offsets)

    @property
    def lengths(self) -> IntArray:
        return np.diff(self.offsets)


def extract_ragged(plan: ExtractionPlan, series: Mapping[str, RaggedSeries]) -> FloatArray:
    """Features of steps of different lengths; returns ``(n_steps, n_columns)``."""
    missing = [name for name in plan.series if name not in series]
    if missing:
        raise FeatureConfigError(f"missing series {missing}; present: {', '.join(series)}")
    ragged = [series[name] for name in plan.series]
    n_steps = ragged[0].offsets.size - 1
    if any(r.offsets.size - 1 != n_steps for r in ragged):
        raise ValueError("every series must have one entry per step")
    n_series = len(ragged)
    grid = _grid(plan, n_steps)
    lengths = np.stack([r.lengths for r in ragged], axis=1).ravel()  # cell = step * n_series + s
    by_length = np.argsort(lengths, kind="stable")
    for cells in np.split(by_length, np.flatnonzero(np.diff(lengths[by_length])) + 1):
        n_samples = int(lengths[cells[0]]) if cells.size else 0
        if n_samples == 0:
            continue
        row_step, row_series = np.divmod(cells, n_series)
        rows = np.empty((cells.size, n_samples))
        for s in np.unique(row_series):
            here = row_series == s
            starts = ragged[s].offsets[row_step[here]]
            rows[here] = ragged[s].values[starts[:, np.newaxis] + np.arange(n_samples)]
        _fill(plan, grid, rows, cells, row_series)
    return _columns(plan, grid, n_steps)


def not_computed(
    columns: Sequence[str], step_ids: npt.ArrayLike, values: FloatArray
) -> dict[str, list[int]]:
    """For every column with a NaN, the ids of the steps where it could not be computed."""
    ids = np.asarray(step_ids)
    return {
        column: ids[np.isnan(values[:, c])].tolist()
        for c, column in enumerate(columns)
        if np.isnan(values[:, c]).any()
    }
