"""Stage holdout_score: every classifier on the held-out continuous states, beside its
out-of-fold figure.

    python stages/holdout_score.py

Reads data/holdout.parquet (the holdout stage) and first checks, on the states themselves,
that no held-out state is in data/labels.parquet, data/steps.parquet or the warm-start
library (it stops otherwise). Scores the three families' forests (models/<family>.skops), the
initial-state baseline (models/initial.skops), the top-k arm of every importance method and
the PCA-k arm of the champion's family (each refit on the whole balanced set, with the
full-data top-k of reports/importance) and the served champion at its operating point
(models/champion, through StepClassifier.answer_step). The steps the served visible-fall
rule answers are counted apart (the rule's accuracy on them); the others are scored as
labelled and as a class-balanced resample, every model at the champion's registered
threshold, with bootstrap 95% intervals (modeling/offgrid.py, docs/holdout.md). Writes
reports/holdout/scores.json (every figure) and reports/holdout/metrics.json (DVC metrics:
the headline figures under ``holdout``). MLflow: run ``holdout_score`` with the metrics as
``holdout.*``. The champion's latency on held-out against grid steps is measured by
benchmarks/holdout_latency.py.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
import pandas as pd
import pyarrow.parquet as pq

from step_viability.command_line import stage_parser
from step_viability.config import load_stage_params
from step_viability.dataset.holdout import shared_states, table_states
from step_viability.modeling.offgrid import HeldOutSet, compare_scores
from step_viability.serving.artifact import load_champion
from step_viability.serving.champion import raw_steps
from step_viability.serving.offgrid import (
    fall_rule_served,
    fall_summary,
    predictions_off_grid,
    refusal_summary,
    served_answers,
)
from step_viability.tracking.log import log_json_artifact, log_metrics
from step_viability.tracking.runs import stage_run
from step_viability.workspace import write_json

HEADLINE = ("roc_auc", "balanced_accuracy", "specificity", "recall")


def leaked_states(held_out: np.ndarray, tables: dict[str, Any]) -> dict[str, int]:
    """Per training table (name → parquet path), how many held-out states it holds."""
    return {name: int(shared_states(held_out, table_states(pq.read_table(path))).sum())
            for name, path in tables.items()}


def headline(record: dict[str, Any]) -> dict[str, float]:
    """The DVC metrics of one model: held-out, class-balanced and out-of-fold figures (the
    out-of-fold ones only when the held-out set has one class)."""
    out = {"oof_roc_auc": record["oof"]["roc_auc"],
           "oof_balanced_accuracy": record["oof"]["balanced_accuracy"]}
    held = record["holdout"]
    if held is None:
        return out
    out |= {name: held[name] for name in HEADLINE}
    for name in HEADLINE:
        out[f"{name}_ci95_low"], out[f"{name}_ci95_high"] = held[f"{name}_ci95"]
    return {**out, "balanced_roc_auc": record["holdout_balanced"]["roc_auc"],
            "delta_roc_auc": record["delta_roc_auc"]}


def main(argv: Sequence[str] | None = None) -> None:
    parser = stage_parser(__doc__)
    args = parser.parse_args(argv)
    params = load_stage_params(args.params)
    layout, modeling = params.layout(args.root), params.modeling
    settings = modeling.holdout
    series = tuple(params.features.series)

    held_out = HeldOutSet.read(layout.holdout, series)
    tables = {"labels": layout.labels, "steps": layout.steps, "library": layout.plan_library}
    leaks = leaked_states(held_out.states, {k: v for k, v in tables.items() if v.is_file()})
    if any(leaks.values()):
        parser.exit(2, f"error: held-out states found in training tables: {leaks}\n")
    if len(held_out) == 0:
        parser.exit(2, "error: the held-out set has no labelled state (profiles."
                       f"{params.profile}.n_holdout is {params.active_profile.n_holdout})\n")

    tracked = {"profile": params.profile, "holdout": settings, "model": modeling.model,
               "ablation": modeling.ablation}
    with stage_run("holdout_score", params=tracked,
                   record_path=layout.run_record("holdout_score")):
        manifest, forest = load_champion(layout.champion_dir)
        classifier = manifest.classifier(forest)
        answers = served_answers(classifier, [held_out.step(i) for i in range(len(held_out))])
        rows, predictions = predictions_off_grid(layout, params.features, modeling, held_out,
                                                 answers, manifest, args.n_jobs)
        y = held_out.y[rows]
        models = {name: compare_scores(p.oof, y, p.p_stable, classifier.threshold,
                                       settings.bootstrap, settings.seed)
                  for name, p in predictions.items()}
        falls = answers["visible_fall"].to_numpy() != ""
        status = pq.read_table(layout.holdout, columns=["status"])["status"].to_pylist()
        scores = {
            "n_labelled": len(status),
            "counts": {s: status.count(s) for s in ("stable", "unstable", "failed")},
            "unstable_causes": held_out.unstable_causes(),
            "evaluated": {"n": int(rows.size), "n_stable": int(np.sum(y == 1)),
                          "n_unstable": int(np.sum(y == 0)),
                          "unstable_causes": held_out.subset(rows).unstable_causes(),
                          "excluded_visible_falls": int(falls.sum()),
                          "excluded_undefined_features":
                              int(len(held_out) - falls.sum() - rows.size)},
            "models": models,
            "champion": {"candidate": manifest.candidate, "family": manifest.family,
                         "method": manifest.method, "threshold": classifier.threshold,
                         "served_accuracy": float(np.mean(answers["stable"].to_numpy(bool)
                                                          == (held_out.y == 1)))},
            "visible_falls": fall_summary(answers, held_out, fall_rule_served(classifier)),
            "refusals": refusal_summary(answers),
            "grid_refusals": refusal_summary(served_answers(classifier,
                                                          raw_steps(layout.steps, series))),
            "bootstrap": {"replicates": settings.bootstrap, "seed": settings.seed,
                          "level": 0.95, "stratified": True},
        }
        share = scores["refusals"]["share"]  # None when every held-out step visibly falls
        metrics = {"holdout": {"n": int(rows.size), "visible_falls": scores["visible_falls"]["n"],
                               **({} if share is None else {"refusal_share": share}),
                               "models": {name: headline(r) for name, r in models.items()}}}
        write_json(scores, layout.holdout_result("scores"))
        write_json(metrics, layout.holdout_result("metrics"))
        log_metrics(metrics)
        log_json_artifact(scores, "scores.json")
    table = pd.DataFrame({name: {"oof": r["oof"]["roc_auc"],
                                 **({} if r["holdout"] is None else
                                    {"held-out": r["holdout"]["roc_auc"],
                                     "low": r["holdout"]["roc_auc_ci95"][0],
                                     "high": r["holdout"]["roc_auc_ci95"][1]})}
                          for name, r in models.items()}).T
    print(f"holdout_score: {rows.size} held-out steps scored ({int(falls.sum())} visible "
          f"falls apart), refusal share {scores['refusals']['share']}\n"
          f"{table.to_string(float_format='%.4f')}")


if __name__ == "__main__":
    main()
