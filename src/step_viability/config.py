"""The params.yaml schema: every stage reads its sections through :func:`load_params`, so a
bad value stops the run, with a message naming the parameter, before any work starts.

Top-level sections (unknown keys are rejected at every level):

* ``psv`` — :class:`~step_viability.psv.settings.PSVSettings`, the labelling solver;
* ``features`` — :class:`~step_viability.features.spec.FeaturesConfig`;
* ``compute`` — :class:`~step_viability.compute.ComputeParams`, the Dask executor;
* ``dataset`` — :class:`DatasetParams`: the grid, the filters, where to label and how to
  balance (docs/dataset.md);
* ``profile`` and ``profiles`` — the scale of a run: :class:`ProfileParams` by name
  (``quick`` by default, ``paper`` for the paper's 4000 + 4000);
* ``model``, ``cv``, ``metrics``, ``importance``, ``ablation``, ``tuning`` — the modeling
  sections (:class:`~step_viability.modeling.spec.ModelingParams`), defaults when absent;
* ``champion`` — :class:`~step_viability.serving.spec.ChampionParams`, the register stage.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)

from step_viability.compute import ComputeParams
from step_viability.dataset.filters import FilterSpec
from step_viability.dataset.grid import GridSpec
from step_viability.dataset.schema import POOL_SCHEMA
from step_viability.features.spec import FeaturesConfig
from step_viability.modeling.spec import (
    AblationParams,
    CrossValidationParams,
    ForestParams,
    ImportanceParams,
    MetricsParams,
    ModelingParams,
    TuningParams,
)
from step_viability.psv.settings import PSVSettings
from step_viability.psv.trajectory import SAMPLE_RATE_HZ
from step_viability.serving.spec import ChampionParams

POOL_QUANTITIES = tuple(name for name in POOL_SCHEMA.names if name != "condition_id")


class ParamsError(ValueError):
    """A params.yaml that cannot be used; the message names every offending parameter."""


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class LabelSamplingParams(_Section):
    """``dataset.label_sampling``: where in the pool a labelled subset (``n_label`` set) is
    drawn; with ``n_label: null`` the whole pool is labelled and this section is unused.

    ``method: uniform`` (the default) draws the subset uniformly, so its stable fraction
    estimates the pool's. ``method: border`` is a stratified round-robin
    (``step_viability.dataset.sampling``): equal shares over ``bins`` equal-width bins of
    the label-free pool column ``variable`` over ``value_range`` (rows outside it are never
    drawn), and inside each bin equal shares over the coverage cells of the ten
    initial-state variables, e.g. two bins of the initial CoM vertical velocity over
    [−0.6, −0.2] m/s, next to the −0.6 m/s filter (docs/dataset.md). ``variable``,
    ``value_range`` and ``bins`` are also the bins of the label report in both methods.
    """

    method: Literal["uniform", "border"] = "uniform"
    variable: Literal[POOL_QUANTITIES] = "S1_dCoM_y"  # type: ignore[valid-type]
    value_range: tuple[float, float] = (-0.6, -0.2)
    bins: int = Field(2, ge=1)

    @model_validator(mode="after")
    def _ordered_range(self) -> LabelSamplingParams:
        lo, hi = self.value_range
        if not lo < hi:
            raise ValueError(f"value_range must satisfy low < high, got {self.value_range}")
        return self


class DatasetParams(_Section):
    """``dataset``: the grid and filters of section 2.3, the sampling, and the seed of every
    random choice of the conditions, label and balance stages."""

    grid: GridSpec = GridSpec()
    filters: FilterSpec = FilterSpec()
    label_sampling: LabelSamplingParams = LabelSamplingParams()
    coverage_bins: int = Field(
        2, ge=1, le=8,
        description="equal-width bins per state variable; cells are their combinations")
    seed: int = Field(0, ge=0)


class ProfileParams(_Section):
    """One scale of the pipeline: how many pool conditions to label (``null``: the whole
    pool) and how many stable and unstable steps the balanced table keeps per class."""

    n_label: int | None = Field(None, ge=1)
    n_per_class: int = Field(ge=1)


class Params(_Section):
    """The whole params.yaml."""

    psv: PSVSettings = PSVSettings()
    features: FeaturesConfig
    compute: ComputeParams = ComputeParams()
    dataset: DatasetParams = DatasetParams()
    profiles: dict[str, ProfileParams] = Field(min_length=1)
    profile: str = Field("quick", validate_default=True)
    model: ForestParams = ForestParams()
    cv: CrossValidationParams = CrossValidationParams()
    metrics: MetricsParams = MetricsParams()
    importance: ImportanceParams = ImportanceParams()
    ablation: AblationParams = AblationParams()
    tuning: TuningParams = TuningParams()
    champion: ChampionParams = ChampionParams()

    @field_validator("profile")
    @classmethod
    def _known_profile(cls, profile: str, info: ValidationInfo) -> str:
        profiles = info.data.get("profiles")  # absent when profiles itself is invalid
        if profiles is not None and profile not in profiles:
            raise ValueError(f"profile: {profile!r} is not one of {', '.join(profiles)}")
        return profile

    @model_validator(mode="after")
    def _consistent_sections(self) -> Params:
        """Cross-section checks that would otherwise fail only after labelling."""
        if self.dataset.grid.max_speed > self.psv.max_angular_velocity:
            raise ValueError(
                f"dataset.grid.max_speed ({self.dataset.grid.max_speed}) must not exceed "
                f"psv.max_angular_velocity ({self.psv.max_angular_velocity}): those "
                "conditions would start outside the solver's speed bounds")
        # a step of duration T has floor(T * 1 kHz) + 1 samples; IPOPT may end a hair below
        # the bound, so the shortest step can have one sample less
        shortest = math.floor(self.psv.step_duration[0] * SAMPLE_RATE_HZ)
        if self.champion.min_samples > shortest:
            raise ValueError(
                f"champion.min_samples ({self.champion.min_samples}) must not exceed the "
                f"{shortest} samples of the shortest planned step (psv.step_duration[0] = "
                f"{self.psv.step_duration[0]} s at 1 kHz)")
        longest = math.floor(self.psv.step_duration[1] * SAMPLE_RATE_HZ) + 1
        if self.champion.max_samples < longest:
            raise ValueError(
                f"champion.max_samples ({self.champion.max_samples}) must be at least the "
                f"{longest} samples of the longest planned step (psv.step_duration[1] = "
                f"{self.psv.step_duration[1]} s at 1 kHz)")
        too_small = [name for name, p in self.profiles.items() if p.n_per_class < self.cv.n_splits]
        if too_small:
            raise ValueError(
                f"profiles.{too_small[0]}.n_per_class must be at least cv.n_splits "
                f"({self.cv.n_splits}) for stratified cross-validation")
        return self

    @property
    def active_profile(self) -> ProfileParams:
        """The profile ``profile`` names."""
        return self.profiles[self.profile]

    @property
    def modeling(self) -> ModelingParams:
        """The modeling sections as one :class:`ModelingParams`."""
        return ModelingParams(model=self.model, cv=self.cv, metrics=self.metrics,
                              importance=self.importance, ablation=self.ablation,
                              tuning=self.tuning)


def _describe(error: dict[str, Any]) -> str:
    """``dataset.filters.max_capture_steps: must be >= 1 (got 0)`` for one pydantic error."""
    location = ".".join(str(part) for part in error["loc"])
    context = error.get("ctx") or {}
    bounds = {"greater_than": "gt", "greater_than_equal": "ge", "less_than": "lt",
              "less_than_equal": "le"}
    symbols = {"gt": ">", "ge": ">=", "lt": "<", "le": "<="}
    if error["type"] in bounds:
        key = bounds[error["type"]]
        message = f"must be {symbols[key]} {context[key]}"
    elif error["type"] == "extra_forbidden":
        message = "unknown parameter"
    else:
        message = error["msg"].removeprefix("Value error, ")
    if error["type"] == "value_error" and message.startswith(f"{location}:"):
        return message  # the validator already names the parameter
    prefix = f"{location}: " if location else ""
    if error["type"] == "extra_forbidden" or "input" not in error or isinstance(
            error["input"], dict):
        return f"{prefix}{message}"
    return f"{prefix}{message} (got {error['input']!r})"


def parse_params(data: Any, source: str = "params") -> Params:
    """Validate a parsed params mapping; :class:`ParamsError` lists every bad parameter."""
    if not isinstance(data, dict):
        raise ParamsError(f"{source}: expected a mapping of sections, got {type(data).__name__}")
    try:
        return Params.model_validate(data)
    except ValidationError as error:
        lines = [_describe(item) for item in error.errors()]
        raise ParamsError(f"{source}: invalid parameters:\n  " + "\n  ".join(lines)) from None


def load_stage_params(path: Path | str = "params.yaml") -> Params:
    """:func:`load_params` for a stage's ``main``: a bad file exits (status 2) with the
    message, before the stage does any work."""
    try:
        return load_params(path)
    except ParamsError as error:
        print(f"error: {error}", file=sys.stderr)
        raise SystemExit(2) from None


def load_params(path: Path | str = "params.yaml") -> Params:
    """Read and validate ``path``; :class:`ParamsError` names each offending parameter."""
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as error:
        raise ParamsError(f"{path}: cannot read parameters: {error}") from None
    return parse_params(data, str(path))
