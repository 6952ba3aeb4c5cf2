"""The report: ``reports/report.md``, its figures in ``reports/figures/`` and
``reports/findings.json`` (:func:`write_report`), from what
:mod:`step_viability.report.inputs` reads, :mod:`step_viability.report.analysis` concludes
and :mod:`step_viability.report.markdown` writes out."""

from __future__ import annotations

import shutil
from collections.abc import Mapping, Sequence
from typing import Any

import pandas as pd

from step_viability.paths import PathTable
from step_viability.report import offgrid
from step_viability.report.analysis import report_findings
from step_viability.report.figures import (
    roc_figure,
    save_png,
    series_importance_figure,
    shap_summary_figure,
    top_features_figure,
    tuning_figure,
)
from step_viability.report.inputs import ReportInputs, load_inputs, plan_table, planned_steps
from step_viability.report.markdown import arm_order, render_report
from step_viability.report.stick import planned_step_figure
from step_viability.workspace import write_bytes, write_json, write_text

FULL_ARM = "full"


def draw_figures(inputs: ReportInputs, steps: Mapping[str, Mapping[str, Any]],
                 robot: Any) -> dict[str, Any]:
    """Every figure of the report, by file name."""
    ablation_panels = {}
    for family in inputs.families:
        rows = inputs.ablation_roc[inputs.ablation_roc["family"] == family]
        curves = dict(list(rows.groupby("arm", sort=False)))
        ablation_panels[family] = {**{arm: curves[arm] for arm in arm_order(list(curves))},
                                   FULL_ARM: inputs.rocs[family]}
    importance = inputs.importance
    figures = {
        "roc_families.png": roc_figure({"families and baseline": inputs.rocs},
                                       "Out-of-fold ROC (paper Figure 3)"),
        "roc_ablation.png": roc_figure(ablation_panels, "Top-k, PCA and all features "
                                                        "(paper Figure 6)"),
        "importance_by_series.png": series_importance_figure(
            pd.DataFrame(importance["by_series"])),
        "importance_top_features.png": top_features_figure(pd.DataFrame(importance["top"])),
        "shap_summary.png": shap_summary_figure(inputs.shap),
        "planned_steps.png": planned_step_figure(
            robot, {f"{title} (condition {info['condition_id']})": info["channels"]
                    for title, info in steps.items()}),
    }
    if not inputs.tuning["skipped"]:
        trials = pd.DataFrame([{"family": family, **trial}
                               for family, result in inputs.tuning["families"].items()
                               for trial in result["trials"]])
        figures["tuning_trials.png"] = tuning_figure(trials, inputs.tuning["scoring"])
    if inputs.holdout is not None:
        figures[offgrid.FIGURE] = offgrid.offgrid_figure(inputs.holdout)
    return figures


def write_report(layout: PathTable, families: Sequence[str], profile: str, robot: Any,
                 trunk_range: tuple[float, float], min_com_height: float,
                 served_uri: str, label_fingerprint: str | None = None) -> dict[str, Any]:
    """Write ``reports/report.md``, its figures in ``reports/figures/`` and
    ``reports/findings.json``; returns the findings: the three checked conclusions and the
    two shortcuts of :mod:`step_viability.report.leakage` (PSV bounds ``trunk_range``,
    ``min_com_height``). ``served_uri`` is the registry URI of the profile's champion
    (``models:/<name>@<alias>``); ``label_fingerprint`` is today's labeller's (None: not
    known), against which the report dates the label audit."""
    inputs = load_inputs(layout, families, profile, label_fingerprint)
    steps = planned_steps(layout.steps)
    figures_dir = layout.figures_dir
    if figures_dir.exists():
        shutil.rmtree(figures_dir)  # no figure of an earlier run survives
    for file_name, figure in draw_figures(inputs, steps, robot).items():
        save_png(figure, figures_dir / file_name)
    solver_png = layout.solver_time_figure
    if solver_png.is_file():
        write_bytes(solver_png.read_bytes(), figures_dir / "solver_time.png")
    result = report_findings(inputs, plan_table(layout.steps), trunk_range, min_com_height)
    write_text(render_report(inputs, result, steps, served_uri, solver_png.is_file()),
               layout.report)
    write_json(result, layout.findings)
    return result
