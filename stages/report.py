"""Stage report: reports/report.md, this project's results beside the paper's.

    python stages/report.py

Reads the train, importance, ablate and tune results, reports/dataset/*.json when present and
data/steps.parquet (two planned steps for the stick figure); writes reports/report.md, its
figures in reports/figures/ and reports/findings.json (the paper's three conclusions, checked:
families vs the initial baseline, top-k vs PCA-k, the dominant series; and two shortcuts to
the label: the out-of-fold ROC AUCs of reports/oof/ without the steps that start outside
psv.trunk_range, and the ROC AUC of the planned series' crossing of the PSV's posture
bounds). MLflow: run ``report`` with the findings as metrics and the report and figures as
artifacts.
"""

from __future__ import annotations

from collections.abc import Sequence

import mlflow

from step_viability.config import load_stage_params
from step_viability.report.document import write_report
from step_viability.robot.model import build_model
from step_viability.serving.registry import model_uri, profile_alias
from step_viability.tracking.runs import log_metrics, stage_run
from step_viability.workspace import stage_parser


def main(argv: Sequence[str] | None = None) -> None:
    parser = stage_parser(__doc__, n_jobs_help=None)
    args = parser.parse_args(argv)
    params = load_stage_params(args.params)
    layout = params.layout(args.root)

    families = list(params.features.families)
    with stage_run("report", params={"profile": params.profile, "families": families,
                           "trunk_range": params.psv.trunk_range,
                           "min_com_height": params.psv.min_com_height},
                   record_path=layout.run_record("report")):
        champion = params.champion
        served_uri = model_uri(champion.model_name,
                               alias=profile_alias(champion.alias, params.profile))
        found = write_report(layout, families, params.profile, build_model(),
                             params.psv.trunk_range, params.psv.min_com_height, served_uri)
        log_metrics({
            "families_beating_baseline": sum(c["beats"] for c in
                                             found["families_vs_baseline"].values()),
            "top_k_beating_pca": sum(c["beats"] for arms in found["top_k_vs_pca"].values()
                                     for c in arms.values()),
            "dominant_series_match_paper": found["dominant_series"]["top_two_match_paper"],
            "families_beating_baseline_inside_trunk_range": sum(
                c["beats"] for c in found["trunk_start"]["families_vs_baseline_inside"].values()),
            "plan_exceedance_roc_auc": found["plan_exceedance"]["roc_auc"]["all"],
        })
        mlflow.log_artifact(str(layout.report))
        mlflow.log_artifact(str(layout.findings))
        mlflow.log_artifacts(str(layout.figures_dir), artifact_path="figures")
    print(f"report: {layout.report}")


if __name__ == "__main__":
    main()
