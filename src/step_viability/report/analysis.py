"""What the report concludes, computed from its inputs: ``findings.json``
(:func:`report_findings`). The text of ``report.md`` states these numbers and nothing it
computes itself beyond formatting."""

from __future__ import annotations

from typing import Any

import pandas as pd

from step_viability.features.params import INITIAL
from step_viability.report import findings, offgrid, paper
from step_viability.report.inputs import ReportInputs
from step_viability.report.leakage import (
    leak_scores,
    plan_exceedance_summary,
    trunk_start_summary,
)


def report_findings(inputs: ReportInputs, plans: pd.DataFrame, trunk_range: tuple[float, float],
                    min_com_height: float) -> dict[str, Any]:
    """The paper's three conclusions checked on ours (every family against the
    initial-condition baseline, top-k against PCA-k, the dominant series), the repeated
    columns of the paper's Table 3, and the two shortcuts of
    :mod:`step_viability.report.leakage` on ``plans`` (``inputs.plan_table``) with the PSV
    bounds ``trunk_range`` and ``min_com_height``, and the held-out scores
    (:mod:`step_viability.report.offgrid`)."""
    metrics = {name: inputs.metrics(name) for name in inputs.names}
    exceedance = plan_exceedance_summary(plans, trunk_range, min_com_height)
    balance = inputs.dataset["balance"] or {}
    outside = balance.get("outside_domain")
    return {
        "families_vs_baseline": findings.families_vs_baseline(metrics, INITIAL),
        "top_k_vs_pca": findings.top_k_vs_pca(inputs.ablation["families"]),
        "dominant_series": findings.dominant_series(
            pd.DataFrame(inputs.importance["by_series"])),
        "paper_table3_repeated_arms": list(paper.repeated_table3_arms()),
        "trunk_start": trunk_start_summary(plans, inputs.oof, trunk_range, INITIAL),
        "plan_exceedance": exceedance,
        "leak_scores": leak_scores(exceedance, {name: m["roc_auc"] for name, m in metrics.items()},
                                   INITIAL, None if outside is None else outside["n"]),
        "holdout": offgrid.offgrid_findings(inputs.holdout, inputs.cv_groups),
    }
