"""What the report reads: the result files of the train, importance, ablate and tune stages
(paths of ``step_viability.paths.PathTable``), the dataset reports, the register stage's
champion record, the label audit and the baseline snapshot when present
(:func:`load_inputs`), and from the step table the planned steps it pictures
(:func:`planned_steps`) and the columns its shortcut checks score (:func:`plan_table`)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow.parquet as pq

from step_viability.dataset.schema import ID_COLUMN, LABEL_COLUMN
from step_viability.features.params import INITIAL
from step_viability.modeling.results import load_ablation, load_importance, load_tuning
from step_viability.paths import PathTable
from step_viability.report.leakage import PLAN_SERIES, START_TRUNK
from step_viability.report.stick import PLANNED_STEP_CHANNELS
from step_viability.workspace import read_json, read_optional_json

DATASET_REPORTS = ("conditions", "labels", "balance", "solver_time")


@dataclass(frozen=True)
class ReportInputs:
    """Everything the report shows, read from the stages' files (:func:`load_inputs`)."""

    profile: str
    reports: str                                 # the results directory, e.g. reports/paper
    families: tuple[str, ...]
    train: dict[str, dict[str, Any]]            # name → metrics file (families + initial)
    rocs: dict[str, pd.DataFrame]                # name → OOF ROC points
    oof: dict[str, pd.DataFrame]                 # name → out-of-fold predictions
    importance: dict[str, Any]
    shap: pd.DataFrame
    ablation: dict[str, Any]
    ablation_details: dict[str, Any]
    ablation_roc: pd.DataFrame
    tuning: dict[str, Any]
    dataset: dict[str, Mapping[str, Any] | None]  # conditions, labels, balance, solver_time
    champion: Mapping[str, Any] | None            # reports/serving/champion.json (register)
    audit: Mapping[str, Any] | None = None        # reports/benchmarks/label_audit.json
    label_fingerprint: str | None = None          # today's labeller's (None: not known)
    baseline: Mapping[str, Any] | None = None     # reports/baseline/ (an earlier run)
    holdout: Mapping[str, Any] | None = None      # reports/holdout/scores.json (holdout_score)
    cv_groups: Mapping[str, Any] | None = None    # reports/holdout/cv_groups.json (cv_groups)

    @property
    def names(self) -> tuple[str, ...]:
        return (*self.families, INITIAL)

    def metrics(self, name: str) -> dict[str, float]:
        return self.train[name]["metrics"]


def load_inputs(layout: PathTable, families: Sequence[str], profile: str,
                label_fingerprint: str | None = None) -> ReportInputs:
    """Read the result files of every stage the report needs; the dataset reports are
    optional (``None`` when absent). ``label_fingerprint`` is today's labeller's
    (``dataset.fingerprint.labeller_fingerprint``), to tell whether the label audit measured
    it."""
    names = (*families, INITIAL)
    shap_tables = [pd.read_csv(layout.shap(f)).assign(family=f) for f in families]
    ablation = load_ablation(layout, families)
    return ReportInputs(
        profile=profile,
        reports=layout.reports.as_posix(),
        families=tuple(families),
        train={name: read_json(layout.metrics(name)) for name in names},
        rocs={name: pd.read_csv(layout.roc(name)) for name in names},
        oof={name: pd.read_csv(layout.oof(name)) for name in names},
        importance=load_importance(layout, families),
        shap=pd.concat(shap_tables, ignore_index=True),
        ablation=ablation.metrics,
        ablation_details=ablation.details,
        ablation_roc=ablation.roc,
        tuning=load_tuning(layout, families),
        dataset={name: read_optional_json(layout.dataset_report(name))
                 for name in DATASET_REPORTS},
        champion=read_optional_json(layout.champion_record),
        audit=read_optional_json(layout.label_audit),
        label_fingerprint=label_fingerprint,
        baseline=_baseline(layout, names),
        holdout=read_optional_json(layout.holdout_result("scores")),
        cv_groups=read_optional_json(layout.holdout_result("cv_groups")),
    )


def _baseline(layout: PathTable, names: Sequence[str]) -> dict[str, Any] | None:
    """The snapshot of ``layout.baseline_dir``, or None when there is none."""
    about = read_optional_json(layout.baseline_dir / "about.json")
    if about is None:
        return None
    return {"about": about,
            "labels": read_optional_json(layout.baseline_dir / "labels.json"),
            "findings": read_optional_json(layout.baseline_dir / "findings.json"),
            "metrics": {name: read_optional_json(layout.baseline_dir / "metrics" / f"{name}.json")
                        for name in names}}


def planned_steps(steps_path: Path) -> dict[str, dict[str, Any]]:
    """Per class (``stable``/``unstable``), the step whose margin is closest to its class's
    median (ties: lowest condition id): its id, margin, sample count and channels."""
    index = pq.read_table(steps_path, columns=[ID_COLUMN, LABEL_COLUMN, "margin"]).to_pandas()
    chosen = {}
    for title, label in (("stable", 1), ("unstable", 0)):
        rows = index[index[LABEL_COLUMN] == label].sort_values(ID_COLUMN)
        if rows.empty:
            continue
        distance = (rows["margin"] - rows["margin"].median()).abs()
        chosen[title] = rows.loc[distance.idxmin()]
    ids = [int(row[ID_COLUMN]) for row in chosen.values()]
    table = pq.read_table(steps_path, columns=[ID_COLUMN, *PLANNED_STEP_CHANNELS],
                          filters=[(ID_COLUMN, "in", ids)])
    channels = {int(i): row for i, row in zip(table[ID_COLUMN].to_pylist(), table.to_pylist(),
                                              strict=True)}
    return {title: {"condition_id": int(row[ID_COLUMN]), "margin": float(row["margin"]),
                    "n_samples": len(channels[int(row[ID_COLUMN])]["Q1"]),
                    "channels": {c: np.asarray(channels[int(row[ID_COLUMN])][c])
                                 for c in PLANNED_STEP_CHANNELS}}
            for title, row in chosen.items()}


def plan_table(steps_path: Path) -> pd.DataFrame:
    """The step table's id, label, initial trunk angle and planned series (of
    :mod:`step_viability.report.leakage`)."""
    return pq.read_table(steps_path, columns=[ID_COLUMN, LABEL_COLUMN, START_TRUNK,
                                              *PLAN_SERIES]).to_pandas()
