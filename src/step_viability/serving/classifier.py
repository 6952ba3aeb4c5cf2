"""The served classifier: a planned step's raw series → features → flat forest → P(stable).

A *step* is what the robot's planner has before it takes the step: the series of
``StepClassifier.series`` (e.g. Q3, CoM_y, PSW_x, PSW_y) sampled at 1 kHz, all of the same
length N >= ``min_samples``, every sample finite. :func:`validated_steps` turns a batch of
such steps (a mapping or a table with one cell per series and step) into arrays, and raises
:class:`StepInputError` naming the first problem it finds; the classifier computes only the
champion's feature columns (``ExtractionPlan.select``) and evaluates the forest with
:func:`~step_viability.serving.forest.predict_stable`.

Answer (:meth:`StepClassifier.answer`): a step inside the classifier's domain
(``serving.domain``: physically possible, features within the training envelope) gets the
forest's ``p_stable`` and is predicted stable iff ``p_stable > threshold`` (the convention of
``metrics.threshold``; the threshold is the operating point chosen by the register stage). A
step outside it gets ``in_domain`` false, ``stable`` false, ``p_stable`` 0 and the reasons; the
forest is not asked. A physically possible step whose series visibly fall (``serving.falls``:
Q3 or CoM_y beyond the PSV's bounds by more than any stable balanced step) gets ``stable``
false, ``p_stable`` 0 and the bound it crossed (``visible_fall``); the envelope is not checked
and the forest is not asked, so ``in_domain`` stays true (the answer is vouched for, by the
rule). So ``p_stable > threshold`` is the decision in every case (thresholds are >= 0).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np
import numpy.typing as npt

from step_viability.features.extract import ExtractionPlan, extract
from step_viability.features.registry import BoundFeature
from step_viability.serving.domain import StepDomain, Violation
from step_viability.serving.falls import (
    BOUND_SERIES,
    Fall,
    FallRule,
    answered_fall,
    first_fall,
)
from step_viability.serving.forest import FlatForest, predict_stable

FloatArray = npt.NDArray[np.float64]


class StepInputError(ValueError):
    """A request the classifier cannot answer: the message names the problem."""


@dataclass(frozen=True)
class ColumnFeature:
    """One input column of the forest: ``feature`` computed on series ``series_index``."""

    column: str
    series_index: int
    feature: BoundFeature


@dataclass(frozen=True)
class Answer:
    """The answer for one step: ``p_stable`` (the forest's, 0 outside the domain or for a
    visible fall), ``stable`` (in the domain, no visible fall and ``p_stable > threshold``),
    the domain ``violations`` (none: in the domain) and the visible ``fall`` (``None``:
    none)."""

    p_stable: float
    stable: bool
    violations: tuple[Violation, ...] = ()
    fall: Fall | None = None

    @property
    def in_domain(self) -> bool:
        return not self.violations

    @property
    def first_bound(self) -> int:
        """The index (``StepDomain.bound_names``) of the first bound broken, -1 if none: what
        the C export reports."""
        return self.violations[0].bound if self.violations else -1

    @property
    def domain(self) -> str:
        """Every bound the step broke, ``"; "``-separated; empty in the domain."""
        return "; ".join(v.message for v in self.violations)

    @property
    def visible_fall(self) -> str:
        """The bound the step's series visibly cross (``serving.falls.FALL_BOUNDS``); empty
        when they do not (or the rule was not checked: outside the physical bounds):
        ``serving.falls.answered_fall``."""
        return answered_fall(self)

    @property
    def fall_bound(self) -> int:
        """The index of :attr:`visible_fall` in ``FALL_BOUNDS``, -1 if none: what the C
        export reports."""
        return -1 if self.fall is None else self.fall.bound


@dataclass(frozen=True, eq=False)
class StepClassifier:
    """Features ``plan`` (its ``columns`` are the forest's inputs, in order) over the series
    ``plan.series``, the flat ``forest``, the decision ``threshold``, the accepted step
    lengths, the ``domain`` (over the same series and columns) and the visible-fall rule
    ``falls`` (``None``: not applied)."""

    plan: ExtractionPlan
    forest: FlatForest
    threshold: float
    min_samples: int
    max_samples: int
    domain: StepDomain
    falls: FallRule | None = None

    def __post_init__(self) -> None:
        if len(self.plan.columns) != self.forest.n_features:
            raise ValueError(f"the plan computes {len(self.plan.columns)} columns, the forest "
                             f"takes {self.forest.n_features}")
        if (self.domain.series, self.domain.envelope.columns) != (self.series, self.columns):
            raise ValueError(f"the domain is over series {self.domain.series} and columns "
                             f"{self.domain.envelope.columns}, the classifier's are "
                             f"{self.series} and {self.columns}")

    @property
    def series(self) -> tuple[str, ...]:
        return self.plan.series

    @cached_property
    def fall_rows(self) -> tuple[tuple[str, int], ...]:
        """The series of ``FALL_BOUNDS`` among the classifier's and their rows in a step (none
        without a rule): what the rule reads."""
        if self.falls is None:
            return ()
        return tuple((s, self.series.index(s)) for s in dict.fromkeys(BOUND_SERIES)
                     if s in self.series)

    def _fall(self, step: FloatArray) -> Fall | None:
        rows = self.fall_rows
        if not rows:
            return None
        return first_fall({s: step[row] for s, row in rows}, self.falls)

    @property
    def columns(self) -> tuple[str, ...]:
        return self.plan.columns

    def column_features(self) -> list[ColumnFeature]:
        """For every forest input, the feature and the series it is computed on."""
        n_tasks = len(self.plan.tasks)
        cells = (np.arange(len(self.series) * n_tasks) if self.plan.column_cells is None
                 else self.plan.column_cells)
        return [ColumnFeature(column, int(cell // n_tasks), self.plan.tasks[cell % n_tasks].feature)
                for column, cell in zip(self.columns, cells, strict=True)]

    def features(self, step: FloatArray) -> FloatArray:
        """The forest's inputs for one validated step ``(n_series, N)``; raises
        :class:`StepInputError` when a feature is undefined for it (a constant series, say)."""
        values = extract(self.plan, step)[0]
        undefined = [c for c, v in zip(self.columns, values, strict=True) if not np.isfinite(v)]
        if undefined:
            raise StepInputError(f"features undefined for this step: {', '.join(undefined)} "
                                 "(a constant or degenerate series?)")
        return values

    def _step_features(self, i: int, step: FloatArray) -> FloatArray:
        try:
            return self.features(step)
        except StepInputError as error:
            raise StepInputError(f"step {i}: {error}") from None

    def predict_proba(self, steps: Sequence[FloatArray]) -> FloatArray:
        """The forest's P(stable) of every validated step (see :func:`validated_steps`),
        without the domain check: the served answer is :meth:`answer`'s."""
        X = np.empty((len(steps), len(self.columns)))
        for i, step in enumerate(steps):
            X[i] = self._step_features(i, step)
        return predict_stable(self.forest, X)

    def answer(self, steps: Sequence[FloatArray],
               threshold: float | None = None) -> list[Answer]:
        """The :class:`Answer` of every validated step: the physical bounds on its samples
        first (features are not computed for an impossible step), then the visible-fall rule
        on its samples (nor for a step that visibly falls), then the features (raises
        :class:`StepInputError` when one is undefined) and their envelope, then the forest on
        the steps in the domain that do not fall; stable iff the forest was asked and
        ``p_stable > threshold`` (default: the registered ``self.threshold``)."""
        threshold = self.threshold if threshold is None else threshold
        X = np.empty((len(steps), len(self.columns)))
        broken: list[list[Violation]] = []
        falls: list[Fall | None] = []
        for i, step in enumerate(steps):
            violations = self.domain.series_violations(step)
            fall = None if violations else self._fall(step)
            if not violations and fall is None:
                X[i] = self._step_features(i, step)
                violations = self.domain.feature_violations(X[i])
            broken.append(violations)
            falls.append(fall)
        asked = [i for i, (violations, fall) in enumerate(zip(broken, falls, strict=True))
                 if not violations and fall is None]
        if len(asked) == len(steps):
            p_stable = predict_stable(self.forest, X)
        else:
            p_stable = np.zeros(len(steps))
            if asked:
                p_stable[asked] = predict_stable(self.forest, X[asked])
        return [Answer(p, not violations and fall is None and p > threshold, tuple(violations),
                       fall)
                for p, violations, fall in zip(p_stable.tolist(), broken, falls, strict=True)]

    def validated(self, rows: Sequence[Mapping[str, Any]]) -> list[FloatArray]:
        """:func:`validated_steps` with this classifier's series and length bounds."""
        return validated_steps(rows, self.series, self.min_samples, self.max_samples)

    def answer_step(self, series: Mapping[str, Any]) -> Answer:
        """The :class:`Answer` for one step given as ``{series name: samples}``: the robot's
        call (raises :class:`StepInputError` for a malformed step)."""
        return self.answer(self.validated([series]))[0]

    def predict_step(self, series: Mapping[str, Any]) -> float:
        """``answer_step(series).p_stable``: the forest's P(stable), 0 outside the domain or
        for a visible fall."""
        return self.answer_step(series).p_stable


def _samples(value: Any, where: str) -> FloatArray:
    """``value`` as a flat float64 array of finite samples, or :class:`StepInputError`."""
    if type(value) is np.ndarray and value.ndim == 1 and value.dtype == np.float64:
        array = value  # the in-process caller's array: nothing to convert
    else:
        array = _float_array(value, where)
    if not np.isfinite(array).all():
        bad = int(np.flatnonzero(~np.isfinite(array))[0])
        raise StepInputError(f"{where}: sample {bad} is {array[bad]} (NaN and infinity are "
                             "not allowed)")
    return array


def _float_array(value: Any, where: str) -> FloatArray:
    """``value`` as a flat float64 array, or :class:`StepInputError`."""
    if value is None or (isinstance(value, float) and math.isnan(value)):
        raise StepInputError(f"{where}: no samples (null, or the series is missing from this "
                             "step)")
    if isinstance(value, (str, bytes, Mapping)) or np.isscalar(value):
        raise StepInputError(f"{where}: expected an array of numbers, got {type(value).__name__}")
    try:
        array = np.asarray(value)
    except ValueError:
        raise StepInputError(f"{where}: expected a flat array of numbers, got nested arrays "
                             "of different lengths") from None
    if array.ndim != 1:
        raise StepInputError(f"{where}: expected a flat array of numbers, got shape "
                             f"{array.shape}")
    if array.dtype.kind == "O" and all(
            isinstance(v, int | float) and not isinstance(v, bool) for v in array):
        try:  # Python integers beyond int64 make an object array
            array = np.array([float(v) for v in array])
        except OverflowError:
            raise StepInputError(f"{where}: a sample is beyond the range of a double") from None
    if array.dtype.kind not in "iuf":
        odd = next((v for v in array if isinstance(v, bool | np.bool_) or not isinstance(
            v, int | float | np.integer | np.floating)), array[0] if array.size else None)
        raise StepInputError(f"{where}: expected numbers, got {odd!r} "
                             f"({type(odd).__name__})")
    return array.astype(np.float64)


def validated_steps(rows: Sequence[Mapping[str, Any]], series: Sequence[str],
                    min_samples: int, max_samples: int) -> list[FloatArray]:
    """Each row ``{series name: samples}`` as a ``(len(series), N)`` array in ``series``
    order; raises :class:`StepInputError` for an empty batch, a missing or extra series, a
    sample that is not a finite number, a series shorter than ``min_samples`` or longer than
    ``max_samples``, or series of different lengths within a step."""
    if len(rows) == 0:
        raise StepInputError("empty batch: send at least one step")
    expected = list(series)
    steps = []
    for i, row in enumerate(rows):
        names = list(row)
        missing = [s for s in expected if s not in row]
        extra = [s for s in names if s not in expected]
        if missing or extra:
            raise StepInputError(
                f"step {i}: " + "; ".join(
                    part for part in (f"missing series {missing}" if missing else "",
                                      f"unexpected series {extra}" if extra else "") if part)
                + f" (expected exactly {expected})")
        arrays = [_samples(row[s], f"step {i}, series {s!r}") for s in expected]
        lengths = {s: a.size for s, a in zip(expected, arrays, strict=True)}
        if len(set(lengths.values())) > 1:
            raise StepInputError(f"step {i}: series of different lengths {lengths}; every "
                                 "series of a step is sampled at the same instants")
        n = arrays[0].size
        if n < min_samples:
            raise StepInputError(f"step {i}: {n} samples; at least {min_samples} are needed "
                                 f"({min_samples} ms at 1 kHz)")
        if n > max_samples:
            raise StepInputError(f"step {i}: {n} samples; at most {max_samples} are accepted")
        steps.append(np.stack(arrays))
    return steps
