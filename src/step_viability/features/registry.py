"""The features by name, each with the parameters its function accepts.

A feature's parameters are the keyword parameters of its function after the batch ``x``: their
annotations (with pydantic constraints) and defaults are the single source of truth, turned into
a strict pydantic model that rejects unknown names, wrong types and out-of-range values.
"""

from __future__ import annotations

import inspect
import typing
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from pydantic import BaseModel, ConfigDict, ValidationError, create_model

from step_viability.features import advanced, statistical, temporal
from step_viability.features._common import Batch, Values

FeatureFunction = Callable[..., Values]


class FeatureConfigError(ValueError):
    """An unknown feature, family or series, or a bad feature parameter."""


@dataclass(frozen=True)
class Feature:
    name: str
    function: FeatureFunction
    params_model: type[BaseModel]


@dataclass(frozen=True)
class BoundFeature:
    """A feature with validated parameters (defaults filled in), ready to run on a batch."""

    name: str
    params: Mapping[str, Any]
    function: FeatureFunction

    def __call__(self, x: Batch) -> Values:
        return self.function(x, **self.params)


def _params_model(function: FeatureFunction) -> type[BaseModel]:
    hints = typing.get_type_hints(function, include_extras=True)
    parameters = list(inspect.signature(function).parameters.values())[1:]
    fields: dict[str, Any] = {p.name: (hints[p.name], p.default) for p in parameters}
    return create_model(
        f"{function.__name__}_params",
        __config__=ConfigDict(extra="forbid", strict=True, frozen=True),
        **fields,
    )


def _feature(function: FeatureFunction) -> Feature:
    return Feature(function.__name__, function, _params_model(function))


FEATURES: dict[str, Feature] = {
    feature.name: feature
    for feature in map(
        _feature,
        (
            statistical.mean,
            statistical.variance,
            statistical.skewness,
            statistical.kurtosis,
            statistical.minimum,
            statistical.maximum,
            statistical.quantile,
            temporal.length,
            temporal.peaks,
            temporal.mean_crossings,
            temporal.longest_run_above_mean,
            temporal.longest_run_below_mean,
            temporal.mean_abs_change,
            temporal.autocorr_mean,
            advanced.tra,
            advanced.c3,
            advanced.corr_dim,
            advanced.hurst_rs,
            advanced.dfa,
        ),
    )
}


def available_features() -> list[str]:
    return sorted(FEATURES)


def bind_feature(name: str, params: Mapping[str, Any] | None = None) -> BoundFeature:
    """The feature ``name`` with ``params`` validated; raises ``FeatureConfigError`` naming the
    available features for an unknown name, or the offending parameter for a bad value."""
    feature = FEATURES.get(name)
    if feature is None:
        raise FeatureConfigError(
            f"unknown feature {name!r}; available features: {', '.join(available_features())}"
        )
    try:
        validated = feature.params_model.model_validate(dict(params or {}))
    except ValidationError as error:
        problems = "; ".join(
            f"parameter {'.'.join(str(part) for part in problem['loc'])!r}: {problem['msg']}"
            for problem in error.errors()
        )
        raise FeatureConfigError(f"feature {name!r}: {problems}") from None
    values = {field: getattr(validated, field) for field in type(validated).model_fields}
    return BoundFeature(name, values, feature.function)


def registered(feature: BoundFeature) -> BoundFeature:
    """``feature`` checked against the registry, for one not made by :func:`bind_feature`:
    ``FeatureConfigError`` unless it is bound to the registry's function of its name and its
    parameters are the ones :func:`bind_feature` validates them to (defaults filled in)."""
    known = FEATURES.get(feature.name)
    if known is not None and feature.function is not known.function:
        raise FeatureConfigError(f"feature {feature.name!r} is bound to {feature.function!r}, "
                                 "not the registry's function")
    bound = bind_feature(feature.name, dict(feature.params))
    if dict(bound.params) != dict(feature.params):
        raise FeatureConfigError(f"feature {feature.name!r}: parameters {dict(feature.params)} "
                                 f"are not the validated {dict(bound.params)}")
    return bound
