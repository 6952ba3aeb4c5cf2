"""The params.yaml schema: every stage reads its sections through :func:`load_params`, so a
bad value stops the run, with a message naming the parameter, before any work starts.

Top-level sections (unknown keys are rejected at every level):

* ``psv`` — :class:`~step_viability.psv.params.PSVParams`, the labelling solver;
* ``features`` — :class:`~step_viability.features.params.FeaturesParams`;
* ``compute`` — :class:`~step_viability.compute.params.ComputeParams`, the Dask executor;
* ``dataset`` — :class:`~step_viability.dataset.params.DatasetParams`: the grid, the
  filters, where to label and how to balance (docs/dataset.md);
* ``profile`` and ``profiles`` — the scale of a run:
  :class:`~step_viability.dataset.params.ProfileParams` by name
  (``quick`` by default, ``paper`` for the paper's 4000 + 4000);
* ``reports`` — the directory of this run's results (``Layout.reports``). ``dvc.yaml``
  interpolates it into every results path, and it must be the active profile's
  ``reports``, so a paper run (``-S profile=paper -S reports=reports/paper``) cannot
  overwrite the quick profile's committed results;
* ``model``, ``cv``, ``metrics``, ``importance``, ``ablation``, ``tuning`` — the modeling
  sections (:class:`~step_viability.modeling.params.ModelingParams`), defaults when absent;
* ``champion`` — :class:`~step_viability.serving.params.ChampionParams`, the register stage.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Any

import yaml
from pydantic import (
    Field,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_validator,
)

from step_viability.compute.params import ComputeParams
from step_viability.dataset.params import DatasetParams, ProfileParams
from step_viability.features.params import FeaturesParams
from step_viability.modeling.params import ModelingParams
from step_viability.psv.params import PSVParams
from step_viability.psv.trajectory import SAMPLE_RATE_HZ
from step_viability.serving.params import ChampionParams
from step_viability.workspace import DEFAULT_REPORTS, Layout

DEFAULT_PROFILE = "quick"


class ParamsError(ValueError):
    """A params.yaml that cannot be used; the message names every offending parameter."""


class Params(ModelingParams):
    """The whole params.yaml: the modeling sections (inherited from :class:`ModelingParams`)
    and the others."""

    psv: PSVParams = PSVParams()
    features: FeaturesParams
    compute: ComputeParams = ComputeParams()
    dataset: DatasetParams = DatasetParams()
    profiles: dict[str, ProfileParams] = Field(min_length=1)
    profile: str = Field(DEFAULT_PROFILE, validate_default=True)
    reports: Path = DEFAULT_REPORTS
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
        if self.reports != self.active_profile.reports:
            raise ValueError(
                f"reports: {self.reports.as_posix()!r} is not the results directory of "
                f"profile {self.profile!r} ({self.active_profile.reports.as_posix()!r}); run "
                f"with -S profile={self.profile} -S "
                f"reports={self.active_profile.reports.as_posix()}")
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

    def layout(self, root: Path) -> Layout:
        """The stages' path table for the workspace ``root`` and this run's ``reports``."""
        return Layout(root, self.reports)

    @property
    def modeling(self) -> ModelingParams:
        """The modeling sections as one :class:`ModelingParams`."""
        return ModelingParams(**{name: getattr(self, name) for name in ModelingParams.model_fields})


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
