"""``champion:`` section of params.yaml, read by the register stage: which trained model
becomes the champion, its operating point, what the served model accepts and where it is
registered (docs/serving.md). Unknown keys and out-of-range values are rejected, naming the
parameter."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, StrictBool, model_validator

from step_viability.section import ParamsSection

SelectionRule = Literal["best_top_k", "best_overall", "latency_budget"]


class ChampionParams(ParamsSection):
    """How the champion is chosen and served.

    ``rule``: ``best_top_k`` (default) — highest out-of-fold ROC AUC among the top-k
    forests of the ablation (``ablation.k`` features of one family ranked by one importance
    method); ``best_overall`` — the same among the top-k forests and the full-family
    forests; ``latency_budget`` — the best of those whose measured single-step p99 is within
    ``latency_budget_ms``. Candidates within ``roc_auc_tie`` of the best are tied, and ties
    go to the fewer sensors (distinct series), then the fewer features, then the earlier
    candidate (families in params order, full family before its top-k, methods in
    ``ablation.methods`` order).

    ``envelope_margin``: a served step is in the domain only if every feature lies within
    ``[min − m·(max − min), max + m·(max − min)]`` of the training steps (``serving.domain``).

    ``fall_rule``: the served model answers a step whose Q3 or CoM_y cross ``psv.trunk_range``
    or ``psv.min_com_height`` by more than any stable balanced step (``data/steps.parquet``,
    certified plans) does as unstable, naming the bound, without asking the forest
    (``serving.falls``); ``false`` serves the forest alone (``fall_rule: null`` in the
    artifact). A YAML boolean.
    """

    rule: SelectionRule = "best_top_k"
    latency_budget_ms: float = Field(0.5, gt=0.0, description="p99 bound of rule latency_budget")
    roc_auc_tie: float = Field(0.0, ge=0.0, lt=0.5)
    target_specificity: float = Field(
        0.95, gt=0.0, le=1.0,
        description="the threshold is the lowest with out-of-fold specificity >= this")
    min_samples: int = Field(
        150, ge=2, description="shortest step the served model accepts [samples at 1 kHz]")
    max_samples: int = Field(
        10_000, ge=2, description="longest step accepted: bounds the cost of one request")
    envelope_margin: float = Field(
        0.05, ge=0.0, le=1.0,
        description="the training envelope of every feature, widened by this fraction of its "
                    "range at each end (serving.domain)")
    fall_rule: StrictBool = Field(
        True, description="answer a step whose Q3 or CoM_y visibly cross the PSV's bounds as "
                          "unstable, naming the bound (serving.falls)")
    model_name: str = Field("step-viability", min_length=1)
    alias: str = Field("champion", pattern=r"^[A-Za-z_][A-Za-z0-9_-]*$")
    latency_calls: int = Field(2000, ge=100, description="single-step calls of the profile")
    latency_batch: int = Field(256, ge=1, description="steps per call for the throughput")
    latency_seed: int = 0

    @model_validator(mode="after")
    def _consistent(self) -> ChampionParams:
        if self.alias.lower() == "latest":
            raise ValueError("champion.alias: 'latest' is reserved by MLflow")
        if self.max_samples < self.min_samples:
            raise ValueError(f"champion.max_samples ({self.max_samples}) must be at least "
                             f"champion.min_samples ({self.min_samples})")
        return self
