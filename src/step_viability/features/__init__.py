"""Features of a step's time series (paper, section 2.6): functions, registry, families, extraction.

Definitions, parameter choices, NaN policy and column names: docs/features.md.
"""

from step_viability.features.extract import (
    ExtractionPlan,
    RaggedSeries,
    extract,
    extract_ragged,
    not_computed,
    plan_family,
)
from step_viability.features.params import FeatureEntry, FeaturesParams
from step_viability.features.registry import (
    FEATURES,
    FeatureConfigError,
    available_features,
    bind_feature,
)

__all__ = [
    "FEATURES",
    "ExtractionPlan",
    "FeatureConfigError",
    "FeatureEntry",
    "FeaturesParams",
    "RaggedSeries",
    "available_features",
    "bind_feature",
    "extract",
    "extract_ragged",
    "not_computed",
    "plan_family",
]
