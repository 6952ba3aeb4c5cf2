"""The domain of the served classifier: the planned steps it may vouch for.

A step is *in the domain* when it is physically possible for the robot (every sample within
the physical bounds below) and its features lie in the envelope of the steps the forest was
trained on. Outside the domain the classifier still answers, but does not vouch for the step:
``in_domain`` false, ``stable`` false, ``p_stable`` 0 and a reason naming every bound the step
broke (docs/serving.md). A malformed request (NaN, ragged series, ...) is not a step at all
and stays an error (``classifier.validated_steps``).

**Physical bounds**, from the robot's parameters (``robot.parameters.RobotParameters``: masses
m_i, lengths l_i, CoM distances c_i from each link's proximal joint; links 1 stance tibia,
2 stance femur, 3 trunk, 4 swing femur, 5 swing tibia), in the frame of docs/robot.md (stance
foot at the origin, x forward, y up, absolute angles from the upward vertical). Each holds for
every sample of the step:

* an absolute link angle ``Q1`` … ``Q5``: −π ≤ Q ≤ π (the planner's angles are not wrapped;
  a link turned more than half a turn from upright is no posture of a walking robot);
* the CoM height ``CoM_y``: 0 ≤ CoM_y ≤ h_max, the ground and the highest the whole-body CoM
  can be with the stance foot on the ground,

      h_max = (|a1| + |a2| + |a3| + |a4| + |a5|) / (m1 + m2 + m3 + m4 + m5),
      a1 = m1 (l1 − c1) + (m2 + m3 + m4 + m5) l1,   a2 = m2 (l2 − c2) + (m3 + m4 + m5) l2,
      a3 = m3 c3,   a4 = −(m4 c4 + m5 l4),   a5 = −m5 c5,

  a_i being the coefficient of cos Q_i in Σ m_i y_ci (the link CoMs of
  ``robot.model.link_coms``); the maximum is reached with both legs straight and the trunk
  upright, the stance leg vertical and the swing leg pointing straight up, Q = (0, 0, 0, π, π)
  (RABBIT: 0.390 m; standing with the swing leg down, 0.347 m);
* the swing foot ``(PSW_x, PSW_y)``: PSW_x² + PSW_y² ≤ R², R = l1 + l2 + l4 + l5, the
  stance foot to the hip plus the hip to the swing foot with both legs straight (RABBIT:
  0.60 m); |PSW_x| ≤ R (or |PSW_y| ≤ R) when only one of them is a series.

A series with none of these names has no physical bound (the envelope still applies to its
features). The PSV's *stability* constraints (``psv.trunk_range``, ``psv.min_com_height``,
the swing clearance) are not domain bounds: a step that breaks them is a step the PSV labels
unstable (45 of the 250 stable training steps of the quick profile even leave
``trunk_range`` by up to 0.008 rad between the collocation nodes). A step that crosses the
first two by more than any stable training step is answered by the visible-fall rule
(``serving.falls``), checked after the physical bounds and before the envelope.

**Training envelope**, per forest input column c, with min_c and max_c over the balanced
training steps (the rows the forest was fitted on, as the served classifier computes them)
and the relative ``margin`` (``champion.envelope_margin``):

      low_c = min_c − margin w_c ≤ feature_c ≤ high_c = max_c + margin w_c,
      w_c = max(max_c − min_c, 1e-6 · max(1, |min_c|, |max_c|))

(the floor of the width w_c keeps a column that was constant in training from refusing every
value not bit-identical to it, such as the C export's, equal to Python's to rounding)

Bounds are numbered in the order they are checked (:meth:`StepDomain.bound_names`): per
series bound its lower then its upper end, the reach bounds, then per column its lower then
its upper end. The C export (``serving.c_export``) checks the same bounds with the same
constants in the same order and reports the first one broken.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from functools import cached_property
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

if TYPE_CHECKING:  # the served model imports this module without the robot package (casadi)
    from step_viability.robot.parameters import RobotParameters

FloatArray = npt.NDArray[np.float64]
ANGLE_SERIES = ("Q1", "Q2", "Q3", "Q4", "Q5")
COM_HEIGHT_SERIES = "CoM_y"
SWING_FOOT_SERIES = ("PSW_x", "PSW_y")
MIN_RELATIVE_WIDTH = 1e-6  # floor of an envelope's width, relative to its values (w_c)


def max_com_height(robot: RobotParameters) -> float:
    """h_max [m] of the module docstring: the highest whole-body CoM over every posture with
    the stance foot at the origin, ``Σ|a_i| / Σ m_i``."""
    m1, m2, m3, m4, m5 = robot.m
    l1, l2, _, l4, _ = robot.l
    c1, c2, c3, c4, c5 = robot.c
    coefficients = (m1 * (l1 - c1) + (m2 + m3 + m4 + m5) * l1, m2 * (l2 - c2) + (m3 + m4 + m5) * l2,
                    m3 * c3, -(m4 * c4 + m5 * l4), -m5 * c5)
    return sum(abs(a) for a in coefficients) / sum(robot.m)


def leg_reach(robot: RobotParameters) -> float:
    """R [m] of the module docstring: the farthest the swing foot can be from the stance foot,
    ``l1 + l2 + l4 + l5``."""
    return robot.l[0] + robot.l[1] + robot.l[3] + robot.l[4]


@dataclass(frozen=True)
class SeriesBound:
    """``low ≤ x ≤ high`` for every sample x of ``series``; ``low_name``/``high_name`` say what
    each end is (for the reason of an answer)."""

    series: str
    low: float
    high: float
    unit: str
    low_name: str
    high_name: str


@dataclass(frozen=True)
class ReachBound:
    """``x² + y² ≤ radius²`` for every sample of the point (``x``, ``y``) (two series): within
    ``radius`` of the origin, the stance foot."""

    x: str
    y: str
    radius: float
    name: str


@dataclass(frozen=True)
class Envelope:
    """The training ``minimum`` and ``maximum`` of every forest input column and the relative
    ``margin``: ``low``/``high`` of the module docstring."""

    columns: tuple[str, ...]
    minimum: tuple[float, ...]
    maximum: tuple[float, ...]
    margin: float

    @classmethod
    def of(cls, columns: Sequence[str], X: npt.ArrayLike, margin: float) -> Envelope:
        """The envelope of the rows of ``X`` (``(n_steps, len(columns))``; NaN cells, a step
        whose feature is undefined, are left out)."""
        X = np.asarray(X, dtype=np.float64)
        if X.ndim != 2 or X.shape[1] != len(columns):
            raise ValueError(f"expected (n_steps, {len(columns)}) features, got {X.shape}")
        empty = [c for c, defined in zip(columns, np.isfinite(X).any(axis=0), strict=True)
                 if not defined]
        if empty:
            raise ValueError(f"no training step defines {empty}: no envelope")
        return cls(tuple(columns), tuple(map(float, np.nanmin(X, axis=0))),
                   tuple(map(float, np.nanmax(X, axis=0))), float(margin))

    def __post_init__(self) -> None:
        if not len(self.columns) == len(self.minimum) == len(self.maximum):
            raise ValueError("the envelope needs a minimum and a maximum per column")
        if not all(math.isfinite(v) for v in (*self.minimum, *self.maximum, self.margin)):
            raise ValueError("the envelope's bounds and margin must be finite")
        if self.margin < 0 or any(lo > hi for lo, hi in zip(self.minimum, self.maximum,
                                                            strict=True)):
            raise ValueError("the envelope needs minimum <= maximum and a margin >= 0")

    @cached_property
    def width(self) -> FloatArray:
        """w_c of the module docstring: the training range, floored."""
        return np.array([max(hi - lo, MIN_RELATIVE_WIDTH * max(1.0, abs(lo), abs(hi)))
                         for lo, hi in zip(self.minimum, self.maximum, strict=True)])

    @cached_property
    def low(self) -> FloatArray:
        return np.asarray(self.minimum) - self.margin * self.width

    @cached_property
    def high(self) -> FloatArray:
        return np.asarray(self.maximum) + self.margin * self.width


def physical_bounds(robot: RobotParameters, series: Sequence[str]
                    ) -> tuple[tuple[SeriesBound, ...], tuple[ReachBound, ...]]:
    """The physical bounds of the module docstring that apply to ``series``."""
    bounds = [SeriesBound(s, -math.pi, math.pi, "rad", "the angle range", "the angle range")
              for s in series if s in ANGLE_SERIES]
    if COM_HEIGHT_SERIES in series:
        bounds.append(SeriesBound(COM_HEIGHT_SERIES, 0.0, max_com_height(robot), "m",
                                  "the ground", "the robot's reach"))
    reach = leg_reach(robot)
    feet = [s for s in SWING_FOOT_SERIES if s in series]
    if len(feet) == 2:
        return tuple(bounds), (ReachBound(*SWING_FOOT_SERIES, reach, "the legs' reach"),)
    bounds += [SeriesBound(s, -reach, reach, "m", "the legs' reach", "the legs' reach")
               for s in feet]
    return tuple(bounds), ()


@dataclass(frozen=True)
class Violation:
    """A bound a step broke: its index in :meth:`StepDomain.bound_names`, the value that broke
    it (a series' extreme sample, a distance, a feature) and the reason in words."""

    bound: int
    value: float
    message: str


@dataclass(frozen=True)
class StepDomain:
    """The physical ``bounds`` and ``reaches`` on the samples of a step whose rows are
    ``series``, and the ``envelope`` of the forest's input columns (module docstring)."""

    series: tuple[str, ...]
    bounds: tuple[SeriesBound, ...]
    reaches: tuple[ReachBound, ...]
    envelope: Envelope

    def __post_init__(self) -> None:
        named = [b.series for b in self.bounds] + [s for r in self.reaches for s in (r.x, r.y)]
        unknown = [s for s in named if s not in self.series]
        if unknown:
            raise ValueError(f"domain bounds on series {unknown}, not among {self.series}")
        if any(not b.low < b.high for b in self.bounds) or any(
                not r.radius > 0 for r in self.reaches):
            raise ValueError("every series bound needs low < high, every reach a radius > 0")

    @cached_property
    def bound_rows(self) -> tuple[int, ...]:
        """The row of the step each series bound applies to."""
        return tuple(self.series.index(b.series) for b in self.bounds)

    @cached_property
    def reach_index(self) -> tuple[tuple[int, int, float], ...]:
        """Per reach bound: the rows of x and y and ``radius²``, the constant compared."""
        return tuple((self.series.index(r.x), self.series.index(r.y), r.radius * r.radius)
                     for r in self.reaches)

    @property
    def first_envelope_bound(self) -> int:
        """The index of the first envelope bound (column 0's lower end)."""
        return 2 * len(self.bounds) + len(self.reaches)

    def bound_names(self) -> tuple[str, ...]:
        """Every bound as ``what op constant`` (the constant as ``repr``), in checking order."""
        names = []
        for b in self.bounds:
            names += [f"{b.series} >= {b.low!r}", f"{b.series} <= {b.high!r}"]
        names += [f"{r.x}^2 + {r.y}^2 <= {r.radius!r}^2" for r in self.reaches]
        for column, low, high in zip(self.envelope.columns, self.envelope.low,
                                     self.envelope.high, strict=True):
            names += [f"{column} >= {float(low)!r}", f"{column} <= {float(high)!r}"]
        return tuple(names)

    def series_violations(self, step: FloatArray) -> list[Violation]:
        """The physical bounds a validated step (``(len(series), N)``, finite) breaks, in
        checking order; empty when it breaks none."""
        broken: list[Violation] = []
        if self.bounds:  # plain floats: cheaper than arrays for a few bounds
            lowest, highest = step.min(axis=1).tolist(), step.max(axis=1).tolist()
            for k, (b, row) in enumerate(zip(self.bounds, self.bound_rows, strict=True)):
                lo, hi = lowest[row], highest[row]
                if lo < b.low:
                    broken.append(Violation(2 * k, lo, f"{b.series} min {lo:.4g} {b.unit} "
                                            f"below {b.low_name} ({b.low:.4g} {b.unit})"))
                if hi > b.high:
                    broken.append(Violation(2 * k + 1, hi, f"{b.series} max {hi:.4g} {b.unit} "
                                            f"above {b.high_name} ({b.high:.4g} {b.unit})"))
        for k, (r, (ix, iy, squared)) in enumerate(zip(self.reaches, self.reach_index,
                                                       strict=True)):
            x, y = step[ix], step[iy]
            farthest = float((x * x + y * y).max())
            if farthest > squared:
                distance = math.sqrt(farthest)
                broken.append(Violation(2 * len(self.bounds) + k, distance,
                                        f"({r.x}, {r.y}) {distance:.4g} m from the stance foot, "
                                        f"beyond {r.name} ({r.radius:.4g} m)"))
        return broken

    def feature_violations(self, values: FloatArray) -> list[Violation]:
        """The envelope bounds the forest inputs ``values`` (finite) break, in checking order."""
        envelope = self.envelope
        if not ((values < envelope.low).any() or (values > envelope.high).any()):
            return []
        broken = []
        first = self.first_envelope_bound
        for c, (column, v, low, high) in enumerate(zip(envelope.columns, values.tolist(),
                                                       envelope.low.tolist(),
                                                       envelope.high.tolist(), strict=True)):
            if v < low:
                broken.append(Violation(first + 2 * c, v, f"{column} {v:.4g} below the training "
                                        f"envelope [{low:.4g}, {high:.4g}]"))
            if v > high:
                broken.append(Violation(first + 2 * c + 1, v, f"{column} {v:.4g} above the "
                                        f"training envelope [{low:.4g}, {high:.4g}]"))
        return broken

    def to_json(self) -> dict[str, Any]:
        e = self.envelope
        return {"series": list(self.series),
                "bounds": [asdict(b) for b in self.bounds],
                "reaches": [asdict(r) for r in self.reaches],
                "envelope": {"columns": list(e.columns), "minimum": list(e.minimum),
                             "maximum": list(e.maximum), "margin": e.margin}}

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> StepDomain:
        e = data["envelope"]
        return cls(tuple(data["series"]), tuple(SeriesBound(**b) for b in data["bounds"]),
                   tuple(ReachBound(**r) for r in data["reaches"]),
                   Envelope(tuple(e["columns"]), tuple(e["minimum"]), tuple(e["maximum"]),
                            e["margin"]))
