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
from step_viability.features.registry import (
    FEATURES,
    FeatureConfigError,
    available_features,
    bind_feature,
)
from step_viability.features.spec import FeatureEntry, FeaturesConfig

__all__ = [
    "FEATURES",
    "ExtractionPlan",
    "FeatureConfigError",
    "FeatureEntry",
    "FeaturesConfig",
    "RaggedSeries",
    "available_features",
    "bind_feature",
    "extract",
    "extract_ragged",
    "not_computed",
    "plan_family",
]
