"""Settings of the PSV optimal-control problem (the ``psv:`` section of params.yaml)."""

from __future__ import annotations

import math
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator


class PSVSettings(BaseModel):
    """Discretisation, physical constraints, labelling rule and solver options of PSV."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    intervals_per_step: int = Field(10, ge=4, le=200)
    step_duration: tuple[float, float] = (0.15, 0.8)
    min_step_length: float = Field(0.02, ge=0.0)
    max_step_length: float = Field(0.30, gt=0.0)
    min_com_height: float = Field(0.231, ge=0.0)
    swing_clearance: float = Field(0.0, ge=0.0)
    trunk_range: tuple[float, float] = (-math.pi / 2, math.pi / 4)
    friction_coefficient: float | None = Field(1.0, gt=0.0)
    margin_tolerance: float = Field(1e-3, ge=0.0)
    margin_penalty: float = Field(100.0, gt=0.0)
    height_penalty: float = Field(1000.0, gt=0.0)
    height_tolerance: float = Field(1e-4, ge=0.0)
    restarts: int = Field(3, ge=2, le=10)
    max_iter: int = Field(400, ge=10)
    tol: float = Field(1e-3, gt=0.0)
    constraint_tolerance: float = Field(1e-4, gt=0.0)
    mu_strategy: Literal["adaptive", "monotone"] = "adaptive"

    @model_validator(mode="after")
    def _ordered_ranges(self) -> PSVSettings:
        lo, hi = self.step_duration
        if not 0.0 < lo < hi:
            raise ValueError(f"psv.step_duration must satisfy 0 < min < max, got {self.step_duration}")
        if not self.min_step_length < self.max_step_length:
            raise ValueError("psv.min_step_length must be below psv.max_step_length")
        lo, hi = self.trunk_range
        if not lo < hi:
            raise ValueError(f"psv.trunk_range must satisfy min < max, got {self.trunk_range}")
        return self
