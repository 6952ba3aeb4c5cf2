"""Random-forest classifiers of step viability: cross-validation, the paper's metrics, four
feature-importance methods, top-k / PCA-k ablations and nested-CV tuning (``docs/modeling.md``).

Results are plain dataclasses and DataFrames for the stages to write and the report to plot;
nothing here logs, tracks or draws. ``modeling.design`` reads the design matrices (and holds
their rule for non-finite values), ``modeling.results`` reads the stages' result files back.
"""

from step_viability.modeling.ablation import PCA_ARM, AblationArm, AblationResult, ablate
from step_viability.modeling.cross_validation import (
    OOF_COLUMNS,
    CrossValidationResult,
    assign_folds,
    cross_validate,
)
from step_viability.modeling.estimators import make_extra_trees, make_forest, make_pca_forest
from step_viability.modeling.importance import (
    ImportanceResult,
    by_series,
    compute_importances,
    series_of,
    shap_table,
    top_features,
    top_k,
)
from step_viability.modeling.metrics import (
    METRIC_NAMES,
    Evaluation,
    classification_metrics,
    evaluate,
    evaluation_record,
    roc_points,
)
from step_viability.modeling.params import IMPORTANCE_METHODS, ModelingParams
from step_viability.modeling.tuning import TrialCallback, TuningResult, tune, tuned_forest_params

__all__ = [
    "IMPORTANCE_METHODS",
    "METRIC_NAMES",
    "OOF_COLUMNS",
    "PCA_ARM",
    "AblationArm",
    "AblationResult",
    "CrossValidationResult",
    "Evaluation",
    "ImportanceResult",
    "ModelingParams",
    "TrialCallback",
    "TuningResult",
    "ablate",
    "assign_folds",
    "by_series",
    "classification_metrics",
    "compute_importances",
    "cross_validate",
    "evaluate",
    "evaluation_record",
    "make_extra_trees",
    "make_forest",
    "make_pca_forest",
    "roc_points",
    "series_of",
    "shap_table",
    "top_features",
    "top_k",
    "tune",
    "tuned_forest_params",
]
