"""Stage tune: Optuna over the forest's hyper-parameters inside nested CV, per feature family.

    python stages/tune.py

For every family of ``features.families``: ``tune`` (docs/modeling.md) with
``tuning.n_trials`` trials per study; the outer folds are train@<family>'s, so the nested
score compares fold for fold with the untuned forest. Writes reports/tuning.json: per family
the nested 8 metrics (pooled and per fold), the per-outer-fold best inner and held-out
scores, ``best_params`` of the all-rows study and every trial (``study`` = ``outer_<f>`` or
``all rows``). ``n_trials: 0`` skips: the file then says so. MLflow: one child per family
(the 8 nested metrics, ``best.*`` params) and below it one child per trial (its parameters,
``inner_score``, ``duration_s``), logged by the ``on_trial`` hook as each trial ends.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import mlflow
import optuna
import pandas as pd

from step_viability.config import load_stage_params
from step_viability.modeling import TrialCallback, tune
from step_viability.report.results import (
    Layout,
    evaluation_record,
    load_design,
    stage_parser,
    write_json,
)
from step_viability.tracking import child_run, log_metrics, log_params, stage_run

ALL_ROWS_STUDY = "all rows"


def study_name(outer_fold: int | None) -> str:
    """``outer_<f>`` for the study of outer fold f, ``all rows`` for the final study."""
    return ALL_ROWS_STUDY if outer_fold is None else f"outer_{outer_fold}"


def trial_logger(family: str) -> TrialCallback:
    """An ``on_trial`` hook logging each trial as a run nested under the active run."""
    def log_trial(trial: dict[str, Any]) -> None:
        study = study_name(trial["outer_fold"])
        params = {"family": family, "study": study, "trial": trial["trial"],
                  "scoring": trial["scoring"], "n_rows": trial["n_rows"], **trial["params"]}
        with child_run(f"{family}/{study}/trial_{trial['trial']}", params=params):
            log_metrics({"inner_score": trial["value"], "duration_s": trial["duration_s"]})
    return log_trial


def _records(table: pd.DataFrame) -> list[dict[str, Any]]:
    """Rows as dicts with None where the table has NaN (``class_weight: None`` becomes NaN
    in a table; JSON has null for it, not the non-standard NaN)."""
    return table.astype(object).where(table.notna(), None).to_dict(orient="records")


def main(argv: Sequence[str] | None = None) -> None:
    parser = stage_parser(__doc__)
    args = parser.parse_args(argv)
    params = load_stage_params(args.params)
    layout, modeling = Layout(args.root), params.modeling
    settings = modeling.tuning
    optuna.logging.set_verbosity(optuna.logging.WARNING)

    tracked = {"model": modeling.model, "cv": modeling.cv, "metrics": modeling.metrics,
               "tuning": settings}
    header = {"n_trials": settings.n_trials, "scoring": settings.scoring,
              "inner_splits": settings.inner_splits}
    with stage_run("tune", params=tracked, record_path=layout.run_record("tune")):
        if settings.n_trials == 0:
            write_json({**header, "skipped": True, "reason": "tuning.n_trials is 0"},
                       layout.tuning)
            mlflow.set_tag("skipped", "true")
            print("tune: skipped (tuning.n_trials is 0)")
            return
        families = {}
        for family in params.features.families:
            design = load_design(layout, family)
            with child_run(family, params={"family": family, **header}):
                result = tune(design.X, design.y, modeling, args.n_jobs,
                              on_trial=trial_logger(family))
                log_params({"best": result.best_params})
                log_metrics({**result.evaluation.metrics,
                             "best_inner_score": result.best_inner_score})
            trials = result.trials.assign(study=result.trials["outer_fold"].map(
                lambda fold: study_name(None if pd.isna(fold) else int(fold))))
            families[family] = {
                "nested": evaluation_record(result.evaluation),
                "outer_folds": _records(result.outer_folds),
                "best_params": result.best_params,
                "best_inner_score": result.best_inner_score,
                "trials": _records(trials.drop(columns="outer_fold")),
            }
            print(f"tune {family}: nested {settings.scoring} "
                  f"{result.evaluation.metrics[settings.scoring]:.4f}, best {result.best_params}")
        write_json({**header, "skipped": False, "families": families}, layout.tuning)
        mlflow.log_artifact(str(layout.tuning))


if __name__ == "__main__":
    main()
