"""The paper's three conclusions, checked on this project's numbers (never assumed):

1. every feature family beats the initial-condition baseline (section 3.1);
2. the top-5 forest of every importance method beats PCA-5 (section 3.3);
3. Q3, then PSW_x, dominates the importance (section 3.2).

"Beats" means a higher ROC AUC *and* a higher balanced accuracy (the threshold-free ranking
and the balanced hit rate at the threshold); how many of the eight metrics are higher is
reported beside it, so a split verdict is visible.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import pandas as pd

from step_viability.modeling.ablation import PCA_ARM
from step_viability.modeling.metrics import METRIC_NAMES
from step_viability.report.paper import PAPER_DOMINANT_SERIES

HEADLINE_METRICS = ("roc_auc", "balanced_accuracy")


def compare(metrics: Mapping[str, float], reference: Mapping[str, float]) -> dict[str, Any]:
    """``metrics`` against ``reference``: both headline values and their differences, the
    number of the 8 metrics that are strictly higher, and the verdict ``beats``."""
    deltas = {name: metrics[name] - reference[name] for name in METRIC_NAMES}
    return {
        **{name: metrics[name] for name in HEADLINE_METRICS},
        **{f"reference_{name}": reference[name] for name in HEADLINE_METRICS},
        **{f"delta_{name}": deltas[name] for name in HEADLINE_METRICS},
        "n_metrics_higher": sum(delta > 0 for delta in deltas.values()),
        "beats": all(deltas[name] > 0 for name in HEADLINE_METRICS),
    }


def families_vs_baseline(
    metrics: Mapping[str, Mapping[str, float]], baseline: str
) -> dict[str, dict[str, Any]]:
    """Each family's metrics (name → 8 metrics) against the ``baseline`` entry."""
    return {name: compare(values, metrics[baseline])
            for name, values in metrics.items() if name != baseline}


def top_k_vs_pca(
    ablation: Mapping[str, Mapping[str, Mapping[str, float]]],
) -> dict[str, dict[str, dict[str, Any]]]:
    """Per family (→ arm → 8 metrics), each top-k arm against the family's PCA arm."""
    return {
        family: {arm: compare(values, arms[PCA_ARM])
                 for arm, values in arms.items() if arm != PCA_ARM}
        for family, arms in ablation.items()
    }


def dominant_series(by_series: pd.DataFrame) -> dict[str, Any]:
    """Which series carry the importance (columns ``family``, ``method``, ``series``,
    ``percent``): per family the series ranked by their percent averaged over methods, the
    leading series of each (family, method), the ranking over every family and method, and
    whether its first two are the paper's (Q3, then PSW_x)."""
    def ranking(rows: pd.DataFrame) -> list[dict[str, Any]]:
        mean = (rows.groupby(["method", "series"], sort=False)["percent"].sum()
                .groupby("series", sort=False).sum() / rows["method"].nunique())
        mean = mean.sort_values(ascending=False, kind="stable")
        return [{"series": s, "mean_percent": float(p)} for s, p in mean.items()]

    leaders = {}
    for (family, method), rows in by_series.groupby(["family", "method"], sort=False):
        best = rows.sort_values("percent", ascending=False, kind="stable").iloc[0]
        leaders.setdefault(family, {})[method] = {"series": best["series"],
                                                  "percent": float(best["percent"])}
    overall = ranking(by_series.assign(method=by_series["family"] + "/" + by_series["method"]))
    top_two = tuple(entry["series"] for entry in overall[:2])
    return {
        "per_family": {family: ranking(rows)
                       for family, rows in by_series.groupby("family", sort=False)},
        "leader_per_method": leaders,
        "overall": overall,
        "paper": list(PAPER_DOMINANT_SERIES),
        "first_matches_paper": bool(top_two[:1] == PAPER_DOMINANT_SERIES[:1]),
        "top_two_match_paper": bool(top_two == PAPER_DOMINANT_SERIES),
    }
