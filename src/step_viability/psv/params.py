"""The ``psv:`` section of params.yaml: the parameters of the PSV optimal-control problem."""

from __future__ import annotations

import math
from typing import Literal

from pydantic import Field, model_validator

from step_viability.section import ParamsSection


class PSVParams(ParamsSection):
    """Discretisation, physical constraints, labelling rule and solver options of PSV.

    Lengths in m, durations in s, angles in rad; see docs/psv.md for each constraint.
    ``min_com_height`` defaults to the dataset's CoM-height filter threshold
    (0.74 · 1.04 · 0.30 m), so a viable plan never sinks below the states the dataset
    starts from.
    """

    intervals_per_step: int = Field(12, ge=4, le=200)
    step_duration: tuple[float, float] = (0.15, 0.45)
    min_step_length: float = Field(0.02, ge=0.0)
    max_step_length: float = Field(0.38, gt=0.0)
    max_angular_velocity: float = Field(20.0, gt=0.0)
    min_com_height: float = Field(0.231, ge=0.0)
    swing_clearance: float = Field(0.0, ge=0.0)
    trunk_range: tuple[float, float] = (-math.pi / 4, math.pi / 4)
    friction_coefficient: float | None = Field(1.0, gt=0.0)
    acceleration_weight: float = Field(0.1, ge=0.0)
    margin_reference: Literal["S2", "S1"] = "S2"
    margin_tolerance: float = Field(1e-3, ge=0.0)
    margin_penalty: float = Field(100.0, gt=0.0)
    violation_penalty: float = Field(1000.0, gt=0.0)
    step1_violation_penalty: float = Field(1e5, gt=0.0)
    stored_step: Literal["psv_plan", "label_blind"] = "psv_plan"
    planner_capture_weight: float = Field(0.0, ge=0.0)
    violation_tolerance: float = Field(1e-4, ge=0.0)
    initial_guess_fractions: tuple[float, ...] = Field((0.5, 0.0, 0.3), min_length=1)
    elastic_restart: bool = True
    warm_start_library: int | None = Field(None, ge=1)
    warm_start_max_iter: int | None = Field(None, ge=10)
    max_resimulation_error: float = Field(0.05, gt=0.0)
    refinement_intervals: tuple[int, ...] = (24, 36)
    max_iter: int = Field(400, ge=10)
    tol: float = Field(1e-3, gt=0.0)
    constraint_tolerance: float = Field(1e-4, gt=0.0)
    mu_strategy: Literal["adaptive", "monotone"] = "adaptive"

    @property
    def uses_library(self) -> bool:
        """The search starts from the warm-start library's certified plans, so labelling
        needs the library file."""
        return self.warm_start_library is not None

    @model_validator(mode="after")
    def _ordered_ranges(self) -> PSVParams:
        lo, hi = self.step_duration
        if not 0.0 < lo < hi:
            raise ValueError(
                f"psv.step_duration must satisfy 0 < min < max, got {self.step_duration}")
        if not self.min_step_length < self.max_step_length:
            raise ValueError("psv.min_step_length must be below psv.max_step_length")
        if not all(0.0 <= f <= 1.0 for f in self.initial_guess_fractions):
            raise ValueError("psv.initial_guess_fractions must lie within [0, 1] (0: the "
                             "shortest step of psv.step_duration, 1: the longest)")
        meshes = (self.intervals_per_step, *self.refinement_intervals)
        if any(b <= a for a, b in zip(meshes, meshes[1:], strict=False)) or meshes[-1] > 200:
            raise ValueError("psv.refinement_intervals must increase from above "
                             "psv.intervals_per_step up to at most 200 ([] for no refinement)")
        if self.warm_start_max_iter is not None and self.warm_start_max_iter > self.max_iter:
            raise ValueError("psv.warm_start_max_iter must be at most psv.max_iter (null: "
                             "psv.max_iter)")
        if self.planner_capture_weight > 0 and self.stored_step != "label_blind":
            raise ValueError("psv.planner_capture_weight weighs the label-blind planner's "
                             "objective: set psv.stored_step to label_blind, or the weight to 0")
        lo, hi = self.trunk_range
        if not lo < hi:
            raise ValueError(f"psv.trunk_range must satisfy min < max, got {self.trunk_range}")
        return self


def cold_search(settings: PSVParams) -> PSVParams:
    """The same search without warm starts (no library, no warm-start iteration limit): how
    the library's own states are labelled."""
    return settings.model_copy(update={"warm_start_library": None,
                                       "warm_start_max_iter": None})
