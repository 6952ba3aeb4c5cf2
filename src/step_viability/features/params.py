"""Schema of the ``features:`` section of params.yaml (pydantic v2, unknown keys rejected).

```yaml
features:
  series: [Q3, CoM_y, PSW_x, PSW_y]
  families:
    statistical:
      - name: quantile
        params: {q: 0.1}
```

Every entry is checked against the registry when the section is validated, so an unknown feature
or a bad parameter fails before any data is read.
"""

from __future__ import annotations

from collections import Counter
from typing import Annotated, Any, Self

from pydantic import BaseModel, ConfigDict, Field, StringConstraints, model_validator

from step_viability.features.registry import BoundFeature, FeatureConfigError, bind_feature
from step_viability.section import ParamsSection

SeriesName = Annotated[str, StringConstraints(pattern=r"^[A-Za-z][A-Za-z0-9_]*$")]
FamilyName = Annotated[str, StringConstraints(pattern=r"^[A-Za-z0-9][A-Za-z0-9_-]*$")]
INITIAL = "initial"
"""The name of the baseline on the initial state (stage ``baseline``, results ``initial``):
no feature family may be called so."""


class FeatureEntry(BaseModel):
    """One feature of a family: its registry name and its parameters (defaults fill the rest)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str
    params: dict[str, Any] = Field(default_factory=dict)

    @model_validator(mode="after")
    def _known_with_valid_params(self) -> Self:
        self.bind()
        return self

    def bind(self) -> BoundFeature:
        return bind_feature(self.name, self.params)


class FeaturesParams(ParamsSection):
    """The series every feature is computed on, and the feature families by name."""

    series: list[SeriesName] = Field(min_length=1)
    families: dict[FamilyName, list[FeatureEntry]] = Field(min_length=1)

    @model_validator(mode="after")
    def _distinct(self) -> Self:
        repeated = [name for name, count in Counter(self.series).items() if count > 1]
        if repeated:
            raise ValueError(f"series listed more than once: {', '.join(repeated)}")
        for family, entries in self.families.items():
            if family == INITIAL:
                raise ValueError(f"family name {INITIAL!r} is the initial-state baseline's; "
                                 "choose another name")
            if not entries:
                raise ValueError(f"family {family!r} has no features")
            feature_labels(entries, family)
        return self

    def family(self, name: str) -> list[FeatureEntry]:
        if name not in self.families:
            raise FeatureConfigError(
                f"unknown family {name!r}; available families: {', '.join(self.families)}"
            )
        return self.families[name]


def _format_value(value: Any) -> str:
    if isinstance(value, BaseModel):
        return "".join(f"-{key}{_format_value(item)}" for key, item in value)
    if isinstance(value, bool):
        return str(value).lower()
    return str(value)


def feature_labels(entries: list[FeatureEntry], family: str = "") -> list[str]:
    """Column label of each entry: its name, suffixed when the name appears several times in the
    family with ``_<param><value>`` for every parameter whose value differs among those entries,
    in the function's parameter order (``tra`` with ``lag: 1`` and ``lag: 5`` gives ``tra_lag1``,
    ``tra_lag5``; a window or radius set gives ``_windows-min8-max_fraction0.25-factor1.2``).
    Raises if two entries are the same feature with the same parameters."""
    bound = [entry.bind() for entry in entries]
    labels = []
    for feature in bound:
        namesakes = [other.params for other in bound if other.name == feature.name]
        if namesakes.count(feature.params) > 1:
            raise FeatureConfigError(
                f"family {family!r}: feature {feature.name!r} appears twice with the same "
                "parameters"
            )
        differing = [key for key in feature.params if len({repr(p[key]) for p in namesakes}) > 1]
        suffix = "".join(f"_{key}{_format_value(feature.params[key])}" for key in differing)
        labels.append(feature.name + suffix)
    return labels
