"""Schema of the ``features:`` section of params.yaml (pydantic v2, unknown keys rejected).

```yaml
features:
  series: [Q3, CoM_y, PSW_x, PSW_y]
  families:
    statistical:
      - name: quantile
        params: {q: 0.1}
```

Every entry is checked against :data:`FEATURE_PARAMETERS` (each feature's parameters: their
types, constraints and defaults) when the section is validated, so an unknown feature or a
bad parameter fails before any data is read. A light module (pydantic and numpy): the
feature functions and their numba kernels live in ``statistical``, ``temporal`` and
``advanced``, and ``registry`` binds each name to its function, checking that the function's
signature declares these same parameters.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Mapping
from typing import Annotated, Any, Literal, Self

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    StringConstraints,
    ValidationError,
    create_model,
    model_validator,
)

from step_viability.features.windows import (
    CORR_DIM_RADII,
    DFA_WINDOWS,
    HURST_WINDOWS,
    LogSpacedRadii,
    LogSpacedWindows,
)
from step_viability.section import ParamsSection

SeriesName = Annotated[str, StringConstraints(pattern=r"^[A-Za-z][A-Za-z0-9_]*$")]
FamilyName = Annotated[str, StringConstraints(pattern=r"^[A-Za-z0-9][A-Za-z0-9_-]*$")]
INITIAL = "initial"
"""The name of the baseline on the initial state (stage ``baseline``, results ``initial``):
no feature family may be called so."""


class FeatureConfigError(ValueError):
    """An unknown feature, family or series, or a bad feature parameter."""


def parameters_model(name: str, fields: Mapping[str, tuple[Any, Any]]) -> type[BaseModel]:
    """The strict model of a feature's parameters: ``fields`` maps each parameter to its
    (annotation, default); unknown names, wrong types and out-of-range values are rejected."""
    return create_model(f"{name}_params",
                        __config__=ConfigDict(extra="forbid", strict=True, frozen=True),
                        **dict(fields))


Lag = Annotated[int, Field(ge=1)]

FEATURE_PARAMETERS: dict[str, type[BaseModel]] = {
    name: parameters_model(name, fields) for name, fields in {
        "mean": {},
        "variance": {},
        "skewness": {"bias_corrected": (bool, False)},
        "kurtosis": {"excess": (bool, True), "bias_corrected": (bool, False)},
        "minimum": {},
        "maximum": {},
        "quantile": {"q": (Annotated[float, Field(ge=0.0, le=1.0)], 0.1),
                     "method": (Literal["higher", "linear"], "higher")},
        "length": {},
        "peaks": {"support": (Annotated[int, Field(ge=1)], 2)},
        "mean_crossings": {"ties": (Literal["strict", "below"], "strict")},
        "longest_run_above_mean": {},
        "longest_run_below_mean": {},
        "mean_abs_change": {},
        "autocorr_mean": {"max_lag": (Annotated[int, Field(ge=0)], 40)},
        "tra": {"lag": (Lag, 1)},
        "c3": {"lag": (Lag, 1)},
        "corr_dim": {"emb_dim": (Annotated[int, Field(ge=1)], 2), "lag": (Lag, 1),
                     "radii": (LogSpacedRadii, CORR_DIM_RADII)},
        "hurst_rs": {"windows": (LogSpacedWindows, HURST_WINDOWS),
                     "corrected": (bool, False), "unbiased": (bool, False)},
        "dfa": {"windows": (LogSpacedWindows, DFA_WINDOWS),
                "order": (Annotated[int, Field(ge=0)], 1), "overlap": (bool, False)},
    }.items()}
"""Every feature by name with the model of its parameters: the keyword parameters of its
function after the batch ``x`` (``registry`` checks that they are the same)."""


def available_features() -> list[str]:
    return sorted(FEATURE_PARAMETERS)


def validated_params(name: str, params: Mapping[str, Any] | None = None) -> dict[str, Any]:
    """The parameters of feature ``name``, validated, defaults filled in; raises
    ``FeatureConfigError`` naming the available features for an unknown name, or the
    offending parameter for a bad value."""
    model = FEATURE_PARAMETERS.get(name)
    if model is None:
        raise FeatureConfigError(
            f"unknown feature {name!r}; available features: {', '.join(available_features())}"
        )
    try:
        validated = model.model_validate(dict(params or {}))
    except ValidationError as error:
        problems = "; ".join(
            f"parameter {'.'.join(str(part) for part in problem['loc'])!r}: {problem['msg']}"
            for problem in error.errors()
        )
        raise FeatureConfigError(f"feature {name!r}: {problems}") from None
    return {field: getattr(validated, field) for field in type(validated).model_fields}


class FeatureEntry(BaseModel):
    """One feature of a family: its registry name and its parameters (defaults fill the rest)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str
    params: dict[str, Any] = Field(default_factory=dict)

    @model_validator(mode="after")
    def _known_with_valid_params(self) -> Self:
        self.validated_params()
        return self

    def validated_params(self) -> dict[str, Any]:
        """The entry's parameters, validated, defaults filled in (:func:`validated_params`)."""
        return validated_params(self.name, self.params)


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
    bound = [(entry.name, entry.validated_params()) for entry in entries]
    labels = []
    for name, params in bound:
        namesakes = [other for other_name, other in bound if other_name == name]
        if namesakes.count(params) > 1:
            raise FeatureConfigError(
                f"family {family!r}: feature {name!r} appears twice with the same "
                "parameters"
            )
        differing = [key for key in params if len({repr(p[key]) for p in namesakes}) > 1]
        suffix = "".join(f"_{key}{_format_value(params[key])}" for key in differing)
        labels.append(name + suffix)
    return labels
