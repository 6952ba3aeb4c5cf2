"""The features by name, each bound to its function.

The parameters of a feature are declared in ``features.params.FEATURE_PARAMETERS`` (light:
params.yaml validates without numba) and are the keyword parameters of its function after
the batch ``x``. Importing this module checks that both say the same (names, types,
constraints and defaults, compared as JSON schemas), so they cannot drift apart.
"""

from __future__ import annotations

import inspect
import typing
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from pydantic import BaseModel

from step_viability.features import advanced, statistical, temporal
from step_viability.features._common import Batch, Values
from step_viability.features.params import (
    FEATURE_PARAMETERS,
    FeatureConfigError,
    available_features,
    parameters_model,
    validated_params,
)

FeatureFunction = Callable[..., Values]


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


def signature_model(function: FeatureFunction) -> type[BaseModel]:
    """The parameters model that ``function``'s signature declares (its keyword parameters
    after the batch, with their annotations and defaults)."""
    hints = typing.get_type_hints(function, include_extras=True)
    parameters = list(inspect.signature(function).parameters.values())[1:]
    return parameters_model(function.__name__,
                            {p.name: (hints[p.name], p.default) for p in parameters})


def feature_of(function: FeatureFunction) -> Feature:
    """The feature of ``function``, with the parameters model that ``FEATURE_PARAMETERS``
    declares for its name; ``FeatureConfigError`` when there is none or when the function's
    signature declares other parameters."""
    name = function.__name__
    declared = FEATURE_PARAMETERS.get(name)
    if declared is None:
        raise FeatureConfigError(f"feature {name!r} has no entry in FEATURE_PARAMETERS")
    if signature_model(function).model_json_schema() != declared.model_json_schema():
        raise FeatureConfigError(
            f"feature {name!r}: the parameters of {function.__module__}.{name} are not the "
            "ones FEATURE_PARAMETERS declares (names, types, constraints, defaults)")
    return Feature(name, function, declared)


FEATURES: dict[str, Feature] = {
    feature.name: feature
    for feature in map(
        feature_of,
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
if sorted(FEATURES) != available_features():
    raise FeatureConfigError("FEATURE_PARAMETERS declares features without a function: "
                             f"{sorted(set(FEATURE_PARAMETERS) - set(FEATURES))}")


def bind_feature(name: str, params: Mapping[str, Any] | None = None) -> BoundFeature:
    """The feature ``name`` with ``params`` validated (``features.params.validated_params``:
    ``FeatureConfigError`` naming the available features for an unknown name, or the
    offending parameter for a bad value)."""
    values = validated_params(name, params)
    return BoundFeature(name, values, FEATURES[name].function)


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
