"""The visible-fall rule of the served model: a planned step whose series cross the PSV's own
posture bounds is answered unstable, naming the bound, without asking the forest.

The PSV (docs/psv.md) bounds the trunk angle by ``psv.trunk_range`` = [lo, hi] and the CoM
height from below by ``psv.min_com_height`` = h_min at every collocation node; a plan that
crosses them needed a fall slack, so no certificate has it: the PSV labels it unstable
(cause ``step1``, ``psv.outcome``). The default balanced set holds no ``step1`` falls
(``dataset.balance.unstable_causes``), so the classifier never sees one: the rule answers such
a step by that definition, not by the forest.
Per bound k of :data:`FALL_BOUNDS`, in this order, the *excess* of a step's 1 kHz series,

    e_0 = lo − min_t Q3(t)          (Q3 below psv.trunk_range, rad)
    e_1 = max_t Q3(t) − hi          (Q3 above psv.trunk_range, rad)
    e_2 = h_min − min_t CoM_y(t)    (CoM_y below psv.min_com_height, m)

and the step *visibly falls* by the first bound with ``e_k > τ_k`` (strictly), where τ is
the rule's tolerance of that series: ``τ_0 = τ_1 = tolerance`` (Q3, rad) and
``τ_2 = com_height_tolerance`` (CoM_y, m). Only the series given are read: a step without
``Q3`` (or ``CoM_y``) is not checked against its bounds.

**The tolerance.** A certified plan meets the bounds at the nodes only; between them its
sampled series may cross slightly (by up to 0.008 rad of Q3 on the quick profile). So τ is
the largest excess of any certified plan p (:func:`certified_tolerances`),

    τ_Q3 = max(0, max_p max(e_0(p), e_1(p))),    τ_CoM = max(0, max_p e_2(p)),

over the stable rows of the balanced set ``data/steps.parquet``, the certificates the forest
is fitted on (the register stage): with ``e > τ`` computed by the same expressions, no stable
balanced step is caught. e_0..e_2 are the terms of the report's untrained crossing score,
``report.leakage.plan_exceedance`` = max_k e_k (a test keeps the two equal; neither layer may
import the other).

**One tolerance per series, not per bound.** The between-node overshoot comes from the
interpolation of the collocated motion, which does not depend on which end of the trunk
range a plan meets; a tolerance per end would be 0 at an end that no certified plan of the
sample happens to cross, and would call the first certificate that does a fall. The units
differ between Q3 (rad) and CoM_y (m), so one number for both would make no sense.

A light module (numpy only): the served model carries it (``artifact.SERVED_SOURCES``), and
the C export (``serving.c_export``) checks the same bounds with the same constants and the
same expressions in the same order.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import asdict, dataclass
from typing import Any, Protocol

import numpy as np

TRUNK_SERIES = "Q3"
COM_HEIGHT_SERIES = "CoM_y"
# The bounds in checking order, by the name an answer gives (index k of the module docstring).
FALL_BOUNDS = ("Q3 below psv.trunk_range", "Q3 above psv.trunk_range",
               "CoM_y below psv.min_com_height")
BOUND_SERIES = (TRUNK_SERIES, TRUNK_SERIES, COM_HEIGHT_SERIES)
BOUND_ABOVE = (False, True, False)  # an upper bound: e = max − limit (else limit − min)


@dataclass(frozen=True)
class FallRule:
    """The PSV's ``trunk_range`` [rad] and ``min_com_height`` [m] and the tolerances of the
    module docstring: ``tolerance`` for Q3 [rad], ``com_height_tolerance`` for CoM_y [m]."""

    trunk_range: tuple[float, float]
    min_com_height: float
    tolerance: float
    com_height_tolerance: float

    def __post_init__(self) -> None:
        lo, hi = (float(v) for v in self.trunk_range)
        object.__setattr__(self, "trunk_range", (lo, hi))
        object.__setattr__(self, "min_com_height", float(self.min_com_height))
        object.__setattr__(self, "tolerance", float(self.tolerance))
        object.__setattr__(self, "com_height_tolerance", float(self.com_height_tolerance))
        values = (lo, hi, self.min_com_height, self.tolerance, self.com_height_tolerance)
        if not all(math.isfinite(v) for v in values):
            raise ValueError(f"a fall rule needs finite bounds and tolerances, got {self}")
        if not lo < hi:
            raise ValueError(f"a fall rule needs trunk_range min < max, got {self.trunk_range}")
        if self.tolerance < 0 or self.com_height_tolerance < 0:
            raise ValueError(f"a fall rule needs tolerances >= 0, got {self}")

    @property
    def limits(self) -> tuple[float, float, float]:
        """The limit of each bound of :data:`FALL_BOUNDS`: lo, hi, h_min."""
        return (*self.trunk_range, self.min_com_height)

    @property
    def tolerances(self) -> tuple[float, float, float]:
        """τ_k per bound of :data:`FALL_BOUNDS`."""
        return (self.tolerance, self.tolerance, self.com_height_tolerance)

    def to_json(self) -> dict[str, Any]:
        return {**asdict(self), "trunk_range": list(self.trunk_range)}

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> FallRule:
        return cls(tuple(data["trunk_range"]), data["min_com_height"], data["tolerance"],
                   data["com_height_tolerance"])


def excesses(series: Mapping[str, np.ndarray], trunk_range: tuple[float, float],
             min_com_height: float) -> tuple[float, float, float]:
    """e_k of the module docstring per bound of :data:`FALL_BOUNDS` (−inf for a bound whose
    series is not in ``series``)."""
    lo, hi = trunk_range
    e = [-math.inf] * 3
    if TRUNK_SERIES in series:
        q3 = np.asarray(series[TRUNK_SERIES], dtype=np.float64)
        e[0], e[1] = lo - float(q3.min()), float(q3.max()) - hi
    if COM_HEIGHT_SERIES in series:
        e[2] = min_com_height - float(np.asarray(series[COM_HEIGHT_SERIES],
                                                 dtype=np.float64).min())
    return e[0], e[1], e[2]


@dataclass(frozen=True)
class Fall:
    """A visible fall: the index of its bound in :data:`FALL_BOUNDS` and the sample that
    crossed it (the series' min or max)."""

    bound: int
    value: float

    @property
    def name(self) -> str:
        return FALL_BOUNDS[self.bound]


def first_fall(series: Mapping[str, np.ndarray], rule: FallRule) -> Fall | None:
    """The first bound of :data:`FALL_BOUNDS` with ``e_k > τ_k`` and the sample beyond it;
    ``None`` when the series do not visibly fall."""
    e = excesses(series, rule.trunk_range, rule.min_com_height)
    for k, (excess, tolerance) in enumerate(zip(e, rule.tolerances, strict=True)):
        if excess > tolerance:
            x = np.asarray(series[BOUND_SERIES[k]], dtype=np.float64)
            return Fall(k, float(x.max() if BOUND_ABOVE[k] else x.min()))
    return None


class AnsweredStep(Protocol):
    """What :func:`answered_fall` reads of an answer (``serving.classifier.Answer``)."""

    @property
    def fall(self) -> Fall | None: ...


def answered_fall(answer: AnsweredStep) -> str:
    """The hook for code that scores served answers: the bound ``answer``'s series visibly
    cross (a name of :data:`FALL_BOUNDS`), ``""`` when they do not, or when the rule was not
    applied (a classifier without one, or a step outside the physical bounds). It is the
    answer's ``visible_fall``, the pyfunc's output column of that name."""
    return "" if answer.fall is None else answer.fall.name


def visible_fall(series: Mapping[str, np.ndarray], rule: FallRule) -> str | None:
    """``None`` when the step's series do not visibly fall by ``rule``; else the name of the
    first bound they cross by more than its tolerance (:data:`FALL_BOUNDS`, e.g.
    ``"Q3 above psv.trunk_range"``): e_k > τ_k of the module docstring, with
    e = (lo − min Q3, max Q3 − hi, h_min − min CoM_y). Reads only the series given."""
    fall = first_fall(series, rule)
    return None if fall is None else fall.name


def certified_tolerances(plans: Iterable[Mapping[str, np.ndarray]],
                         trunk_range: tuple[float, float],
                         min_com_height: float) -> tuple[float, float]:
    """(τ_Q3 [rad], τ_CoM [m]): the largest excess of the certified ``plans`` (each
    ``{series: samples}``) over each series' bounds, 0 when none exceeds them (module
    docstring)."""
    trunk, com = 0.0, 0.0
    for plan in plans:
        e = excesses(plan, trunk_range, min_com_height)
        trunk, com = max(trunk, e[0], e[1]), max(com, e[2])
    return trunk, com


def certified_rule(plans: Iterable[Mapping[str, np.ndarray]], trunk_range: tuple[float, float],
                   min_com_height: float) -> FallRule:
    """The rule of ``trunk_range`` and ``min_com_height`` with :func:`certified_tolerances`
    of ``plans`` (the stable balanced steps)."""
    trunk, com = certified_tolerances(plans, trunk_range, min_com_height)
    return FallRule(trunk_range, min_com_height, trunk, com)
