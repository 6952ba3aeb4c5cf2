"""Choosing the champion among the trained forests, and its operating point.

Candidates (docs/serving.md): for every feature family, the full-family forest of
train@<family> and, for every importance method of the ablation, the forest on that
method's top-k features. A candidate's score is the out-of-fold ROC AUC of its procedure
(for top-k: the nested selection of the ablate stage, so the held-out labels never chose
the features); the model that is served is refitted on every row with the top-k of the
full-data ranking (reports/importance). PCA-k and the initial-state baseline are not
candidates: neither is computed from the planned step's series alone (PCA would also need
its projection on the robot).

Operating point: a step is predicted stable iff ``p_stable > t``. With the out-of-fold
predictions, specificity(t) = TN(t) / N is non-decreasing in t; the threshold is the
smallest t ∈ {0} ∪ {distinct p_stable} with specificity(t) >= the target — the most
sensitive threshold whose false-positive rate 1 − specificity is at most 1 − target.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd

from step_viability.modeling.importance import series_of
from step_viability.modeling.metrics import classification_metrics
from step_viability.serving.params import ChampionParams

ALL_FEATURES = "all"


@dataclass(frozen=True, eq=False)
class Candidate:
    """A trainable model: ``features`` of ``family`` (``method`` ranked them, or
    ``ALL_FEATURES``), scored by the out-of-fold ``oof`` (``y_true``, ``p_stable``), whose
    fold models used ``fold_features`` (empty: ``features`` in every fold)."""

    family: str
    method: str
    features: tuple[str, ...]
    oof: pd.DataFrame
    fold_features: tuple[tuple[str, ...], ...] = ()

    def fold_agreement(self, n_folds: int) -> dict[str, int]:
        """For each deployed feature, how many of the ``n_folds`` fold models used it: how
        far the refit departs from what was scored."""
        if not self.fold_features:
            return dict.fromkeys(self.features, n_folds)
        return {f: sum(f in fold for fold in self.fold_features) for f in self.features}

    @property
    def name(self) -> str:
        return self.family if self.method == ALL_FEATURES else f"{self.family}/top-{self.method}"

    @property
    def is_top_k(self) -> bool:
        return self.method != ALL_FEATURES

    @property
    def sensors(self) -> tuple[str, ...]:
        """Distinct series the features need, in first-use order."""
        return tuple(dict.fromkeys(series_of(c) for c in self.features))

    @property
    def roc_auc(self) -> float:
        return classification_metrics(self.oof["y_true"].to_numpy(),
                                      self.oof["p_stable"].to_numpy())["roc_auc"]


@dataclass(frozen=True)
class Selection:
    """The champion and the table of every candidate considered (JSON-ready rows)."""

    champion: Candidate
    rule: str
    table: list[dict[str, object]]


def select_champion(candidates: Sequence[Candidate], params: ChampionParams,
                    p99_ms: Mapping[str, float] | None = None) -> Selection:
    """Apply ``params.rule`` (see :class:`~step_viability.serving.params.ChampionParams`);
    ``p99_ms`` (candidate name → single-step p99) is needed by ``latency_budget`` only."""
    if params.rule == "latency_budget" and p99_ms is None:
        raise ValueError("champion.rule latency_budget needs the candidates' latencies")
    pool = [c for c in candidates if c.is_top_k or params.rule != "best_top_k"]
    if params.rule == "latency_budget":
        pool = [c for c in pool if p99_ms[c.name] <= params.latency_budget_ms]  # type: ignore[index]
    if not pool:
        raise ValueError(f"no candidate satisfies champion.rule {params.rule!r}"
                         + (f" with champion.latency_budget_ms {params.latency_budget_ms}"
                            if params.rule == "latency_budget" else ""))
    scores = {c.name: c.roc_auc for c in candidates}
    best = max(scores[c.name] for c in pool)
    tied = [c for c in pool if scores[c.name] >= best - params.roc_auc_tie - 1e-12]
    order = {c.name: i for i, c in enumerate(candidates)}
    champion = min(tied, key=lambda c: (len(c.sensors), len(c.features), order[c.name]))
    table = [{"candidate": c.name, "family": c.family, "method": c.method,
              "roc_auc": scores[c.name], "n_features": len(c.features),
              "sensors": list(c.sensors), "eligible": c in pool, "tied_best": c in tied,
              **({"p99_ms": p99_ms[c.name]} if p99_ms is not None else {}),
              "champion": c is champion} for c in candidates]
    return Selection(champion, params.rule, table)


def operating_point(y_true: np.ndarray, p_stable: np.ndarray,
                    target_specificity: float) -> dict[str, float]:
    """The threshold of the module docstring and the 8 metrics there (``threshold``,
    ``n_false_stable``: unstable steps predicted stable, plus the metric names)."""
    y_true = np.asarray(y_true).astype(int)
    p_stable = np.asarray(p_stable, dtype=float)
    unstable = p_stable[y_true == 0]
    if unstable.size == 0:
        raise ValueError("no unstable step in the out-of-fold predictions")
    for threshold in np.unique(np.r_[0.0, p_stable]):
        if np.mean(unstable <= threshold) >= target_specificity:
            break
    metrics = classification_metrics(y_true, p_stable, float(threshold))
    return {"threshold": float(threshold), "target_specificity": target_specificity,
            "n_false_stable": int(np.sum(unstable > threshold)), **metrics}
