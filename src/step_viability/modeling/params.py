"""Parameters of the modeling library: the ``model``, ``cv``, ``metrics``, ``importance``,
``ablation`` and ``tuning`` sections of ``params.yaml``.

Every section rejects unknown keys (``extra="forbid"``) and out-of-range values; pydantic's
``ValidationError`` names the offending parameter by its path (e.g. ``model.n_estimators``),
and the cross-field checks below put the parameter name in their message too.
The defaults are the paper-like configuration (section 3.1: a random forest, K = 5).
"""

from __future__ import annotations

from typing import Annotated, Literal, get_args

from pydantic import Field, ValidationInfo, field_validator, model_validator

from step_viability.section import ParamsSection

# The paper's Table 2 metrics, in its row order (computed in ``modeling.metrics``).
MetricName = Literal[
    "balanced_accuracy",
    "precision",
    "recall",
    "f1",
    "specificity",
    "npv",
    "roc_auc",
    "average_precision",
]
METRIC_NAMES: tuple[MetricName, ...] = get_args(MetricName)

ImportanceMethod = Literal["mdi", "extra_trees", "permutation", "shap"]
IMPORTANCE_METHODS: tuple[ImportanceMethod, ...] = ("mdi", "extra_trees", "permutation", "shap")

ClassWeight = Literal["balanced", "balanced_subsample"] | None
# cv.groups: what grouped K-fold keeps together (``modeling.groups``); none: stratified only.
GroupScheme = Literal["none", "posture", "block"]
FeatureFraction = Annotated[float, Field(gt=0.0, le=1.0)]


class ForestParams(ParamsSection):
    """``model:`` hyper-parameters of the random forest (and of the Extra Trees used for
    importance, which shares them)."""

    n_estimators: int = Field(100, ge=1, description="number of trees")
    max_depth: int | None = Field(None, ge=1, description="null grows trees to purity")
    min_samples_leaf: int = Field(1, ge=1)
    max_features: Literal["sqrt", "log2"] | FeatureFraction = Field(
        "sqrt", description="features tried per split: 'sqrt', 'log2' or a fraction in (0, 1]"
    )
    class_weight: ClassWeight = None
    criterion: Literal["gini", "entropy", "log_loss"] = "gini"
    random_state: int = Field(0, description="seed of the forest (bootstrap and feature draws)")


class CrossValidationParams(ParamsSection):
    """``cv:`` stratified K-fold; the shuffle seed fixes the fold of every row. ``groups``
    other than ``none`` keeps every group of grid states in one fold (stratified group
    K-fold; ``modeling.groups``: ``posture``, or ``block`` of ``block_size`` lattice steps a
    side)."""

    n_splits: int = Field(5, ge=2)
    seed: int = 0
    groups: GroupScheme = Field(
        "none", description="none | posture | block: grid states a fold keeps together")
    block_size: int = Field(2, ge=1, description="lattice steps a side of a block (groups: block)")


class MetricsParams(ParamsSection):
    """``metrics:`` a step is predicted stable iff ``p_stable > threshold``."""

    threshold: float = Field(0.5, ge=0.0, lt=1.0)


class ImportanceParams(ParamsSection):
    """``importance:`` permutation scoring and repeats, SHAP sample, top-k list length."""

    permutation_scoring: MetricName = Field(
        "roc_auc",
        description="metric whose drop is measured (threshold metrics at metrics.threshold)",
    )
    permutation_repeats: int = Field(5, ge=1)
    shap_sample_size: int | None = Field(
        400, ge=1, description="held-out rows explained by SHAP (seeded draw); null = all rows"
    )
    seed: int = Field(0, description="seeds the permutations and the SHAP row draw")
    top_k: int = Field(10, ge=1, description="features listed per method (paper Figure 5)")


class AblationParams(ParamsSection):
    """``ablation:`` forests on the top-k features of each method against PCA-k (Table 3)."""

    k: int = Field(5, ge=1, description="features kept per method and PCA components")
    methods: tuple[ImportanceMethod, ...] = Field(IMPORTANCE_METHODS, min_length=1)
    selection: Literal["nested", "full_data"] = Field(
        "nested",
        description="nested: rank inside each outer training fold (honest); "
        "full_data: rank once on all rows (optimistic, as the paper)",
    )

    @field_validator("methods")
    @classmethod
    def _distinct_methods(
        cls, methods: tuple[ImportanceMethod, ...]
    ) -> tuple[ImportanceMethod, ...]:
        if len(set(methods)) != len(methods):
            raise ValueError(f"methods: duplicate entries in {list(methods)}")
        return methods


class SearchSpace(ParamsSection):
    """``tuning.search_space:`` inclusive [low, high] ranges; class_weight lists choices.
    ``n_estimators`` null (the default) is not searched: a forest's score grows with its
    trees until it levels off, so a search over it mostly finds the largest count; the
    trials then grow ``tuning.search_trees`` trees and the tuned forest ``model.n_estimators``."""

    n_estimators: tuple[int, int] | None = None
    max_depth: tuple[int, int] = (2, 32)
    min_samples_leaf: tuple[int, int] = (1, 20)
    max_features: tuple[FeatureFraction, FeatureFraction] = (0.1, 1.0)
    class_weight: tuple[ClassWeight, ...] = Field((None, "balanced"), min_length=1)

    @field_validator("n_estimators", "max_depth", "min_samples_leaf")
    @classmethod
    def _positive_int_range(cls, bounds: tuple[int, int] | None,
                            info: ValidationInfo) -> tuple[int, int] | None:
        if bounds is None:
            return bounds
        low, high = bounds
        if low < 1 or low > high:
            raise ValueError(f"{info.field_name}: need 1 <= low <= high, got [{low}, {high}]")
        return bounds

    @field_validator("max_features")
    @classmethod
    def _ordered_fraction_range(
        cls, bounds: tuple[float, float], info: ValidationInfo
    ) -> tuple[float, float]:
        low, high = bounds
        if low > high:
            raise ValueError(f"{info.field_name}: need low <= high, got [{low}, {high}]")
        return bounds


class TuningParams(ParamsSection):
    """``tuning:`` Optuna TPE inside nested CV (outer folds = ``cv``), a median pruner over
    the inner folds, and the tuned forest's gain over the default one (``modeling.tuning``).
    A profile's ``tuning_trials`` replaces ``n_trials`` (``config.Params.modeling``)."""

    n_trials: int = Field(40, ge=0, description="trials per study; 0 skips tuning")
    n_startup_trials: int = Field(
        10, ge=1, description="random trials before TPE (and before the pruner) starts; "
        "n_trials must exceed it")
    search_trees: int | None = Field(
        50, ge=1, description="trees of every trial's forest (cheaper trials); null: the "
        "searched n_estimators, or model.n_estimators")
    pruning: bool = Field(True, description="median pruner after each inner fold")
    inner_splits: int = Field(3, ge=2, description="stratified folds of the inner loop")
    scoring: MetricName = Field("roc_auc", description="metric maximised by the inner loop")
    seed: int = Field(0, description="with the family's name, the TPE seed of its studies "
                      "(tuning.family_seed); the inner-fold shuffle and the gain's bootstrap")
    bootstrap: int = Field(2000, ge=100, description="replicates of the gain's interval")
    search_space: SearchSpace = SearchSpace()

    @model_validator(mode="after")
    def _tpe_runs(self) -> TuningParams:
        if 0 < self.n_trials <= self.n_startup_trials:
            raise ValueError(
                f"tuning.n_trials ({self.n_trials}) must exceed tuning.n_startup_trials "
                f"({self.n_startup_trials}), or TPE never runs (0 skips tuning)")
        if self.search_trees is not None and self.search_space.n_estimators is not None:
            raise ValueError("tuning.search_trees: null it to search "
                             "tuning.search_space.n_estimators (a trial grows one or the other)")
        return self


class HoldoutParams(ParamsSection):
    """``holdout:`` how the held-out set of continuous states is scored (docs/holdout.md; its
    size is the profile's ``n_holdout``) and how grouped and random CV are compared."""

    bootstrap: int = Field(2000, ge=100, description="replicates of every bootstrap interval")
    seed: int = Field(0, ge=0, description="seeds the bootstrap and the class-balanced resample")


class ModelingParams(ParamsSection):
    """All sections the modeling library reads, as they appear at the top of params.yaml."""

    model: ForestParams = ForestParams()
    cv: CrossValidationParams = CrossValidationParams()
    metrics: MetricsParams = MetricsParams()
    importance: ImportanceParams = ImportanceParams()
    ablation: AblationParams = AblationParams()
    tuning: TuningParams = TuningParams()
    holdout: HoldoutParams = HoldoutParams()
