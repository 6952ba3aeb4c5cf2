"""The result files of the modeling stages (train, importance, ablate, tune) and how the
report reads them back: one place for the paths (``dvc.yaml`` declares the same ones), the
design matrices the classifiers see, and the table writers.

Design matrices (:func:`load_design`):

- a feature family ``<family>``: ``data/features/<family>.parquet`` (``condition_id``,
  ``label``, ``<series>__<feature>`` columns);
- the baseline ``initial``: the ten initial-state values ``S1_Q1`` … ``S1_dQ5`` of
  ``data/steps.parquet``, each its own "series".

**Non-finite values** (the feature stage writes NaN where a feature is undefined, see
docs/features.md): a column holding NaN or ±inf in any row is dropped, for every row, and
listed with its count of non-finite rows in the metrics file and the report. Rows are never
dropped: the balanced table stays balanced and every model of a family sees the same steps.
Imputation was rejected: PCA and the library's finiteness check refuse NaN, a per-fold
imputer would make the fold estimators pipelines (the importance methods need the forests
themselves), and an imputed value is a feature value no step ever had.

Tables are written deterministically (sorted JSON keys, CSV in row order with
round-tripping floats), so a rerun with the same inputs gives the same bytes.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow.parquet as pq

from step_viability.dataset.labelling import INITIAL_STATE_COLUMNS
from step_viability.dataset.storage import write_json
from step_viability.features.spec import INITIAL
from step_viability.modeling import METRIC_NAMES, Evaluation
from step_viability.tracking.runs import run_record_path

ID_COLUMN = "condition_id"
LABEL_COLUMN = "label"
IMPORTANCE_TABLES = ("features", "by_series", "top")

__all__ = [
    "ID_COLUMN",
    "IMPORTANCE_TABLES",
    "INITIAL",
    "LABEL_COLUMN",
    "AblationResults",
    "Design",
    "Layout",
    "checked_family",
    "evaluation_record",
    "finite_design",
    "load_ablation",
    "load_design",
    "load_importance",
    "load_tuning",
    "read_json",
    "read_optional_json",
    "shap_table",
    "write_csv",
    "write_json",
]


def stage_parser(doc: str, n_jobs_help: str | None = "forest threads",
                 family_help: str | None = None) -> argparse.ArgumentParser:
    """The arguments of every modeling stage: ``--params``, ``--root`` (the workspace),
    ``--n-jobs`` when ``n_jobs_help`` is given and ``--family`` when ``family_help`` is; the
    description is the first line of ``doc``."""
    parser = argparse.ArgumentParser(description=doc.splitlines()[0])
    parser.add_argument("--params", type=Path, default=Path("params.yaml"))
    parser.add_argument("--root", type=Path, default=Path("."), help="the workspace")
    if n_jobs_help is not None:
        parser.add_argument("--n-jobs", type=int, default=1, help=n_jobs_help)
    if family_help is not None:
        parser.add_argument("--family", required=True, help=family_help)
    return parser


def checked_family(parser: argparse.ArgumentParser, family: str, families: Sequence[str],
                   baseline: bool = False) -> str:
    """``family`` when it is a key of ``features.families`` (or, with ``baseline``, the
    initial-state baseline ``initial``); else the parser exits naming the choices."""
    choices = [*families, *([INITIAL] if baseline else [])]
    if family not in choices:
        parser.error(f"--family {family!r}: not one of {choices}")
    return family


@dataclass(frozen=True)
class Layout:
    """Every input and output path of the modeling and report stages, under ``root`` (the
    workspace: the directory of ``dvc.yaml``)."""

    root: Path = Path(".")

    @property
    def steps(self) -> Path:
        return self.root / "data" / "steps.parquet"

    def features(self, family: str) -> Path:
        return self.root / "data" / "features" / f"{family}.parquet"

    def oof(self, name: str) -> Path:
        return self.root / "reports" / "oof" / f"{name}.csv"

    def metrics(self, name: str) -> Path:
        return self.root / "reports" / "metrics" / f"{name}.json"

    def roc(self, name: str) -> Path:
        return self.root / "reports" / "plots" / f"roc_{name}.csv"

    def model(self, name: str) -> Path:
        return self.root / "models" / f"{name}.skops"

    @property
    def importance_dir(self) -> Path:
        return self.root / "reports" / "importance"

    def importance(self, family: str) -> Path:
        """The importance stage of ``family``: ranking, per-series and top-k tables."""
        return self.importance_dir / family / "importance.json"

    def shap(self, family: str) -> Path:
        return self.importance_dir / family / "shap.csv"

    @property
    def ablation_dir(self) -> Path:
        return self.root / "reports" / "ablation"

    def ablation_metrics(self, family: str) -> Path:
        """The DVC metrics of ablate@<family>: per arm the 8 metrics, with ``k``."""
        return self.ablation_dir / family / "metrics.json"

    def ablation_details(self, family: str) -> Path:
        return self.ablation_dir / family / "details.json"

    def ablation_oof(self, family: str) -> Path:
        return self.ablation_dir / family / "oof.csv"

    def ablation_roc(self, family: str) -> Path:
        return self.ablation_dir / family / "roc.csv"

    @property
    def tuning_dir(self) -> Path:
        return self.root / "reports" / "tuning"

    def tuning(self, family: str) -> Path:
        return self.tuning_dir / f"{family}.json"

    @property
    def dataset_dir(self) -> Path:
        return self.root / "reports" / "dataset"

    @property
    def baseline_dir(self) -> Path:
        """A committed snapshot of an earlier run's results (labels.json, findings.json,
        metrics/<name>.json, about.json) that the report compares this run with."""
        return self.root / "reports" / "baseline"

    @property
    def label_audit(self) -> Path:
        """The label audit (``benchmarks/label_audit.py --json``), committed with the labels."""
        return self.root / "reports" / "benchmarks" / "label_audit.json"

    @property
    def report(self) -> Path:
        return self.root / "reports" / "report.md"

    @property
    def figures_dir(self) -> Path:
        return self.root / "reports" / "figures"

    @property
    def findings(self) -> Path:
        return self.root / "reports" / "findings.json"

    @property
    def champion_dir(self) -> Path:
        return self.root / "models" / "champion"

    @property
    def embedded_dir(self) -> Path:
        return self.root / "models" / "embedded"

    @property
    def serving_dir(self) -> Path:
        return self.root / "reports" / "serving"

    @property
    def champion_record(self) -> Path:
        return self.serving_dir / "champion.json"

    def run_record(self, stage: str) -> Path:
        return run_record_path(stage, self.root)


@dataclass(frozen=True)
class Design:
    """The classifier's inputs for one name (a family or ``initial``): ``X`` indexed by
    ``condition_id``, ``y`` (1 = stable) aligned with it, and the columns dropped for
    non-finite values (name → number of non-finite rows)."""

    name: str
    X: pd.DataFrame
    y: pd.Series
    dropped: dict[str, int]

    def summary(self) -> dict[str, Any]:
        """Rows, kept features, stable rows and the dropped columns, JSON-ready."""
        return {"n_rows": len(self.X), "n_features": self.X.shape[1],
                "n_stable": int(self.y.sum()), "dropped_columns": dict(self.dropped)}


def finite_design(name: str, table: pd.DataFrame) -> Design:
    """Split ``table`` (``condition_id``, ``label``, feature columns) into a :class:`Design`,
    dropping every column that is non-finite in any row (module docstring); rows sorted by
    ``condition_id``."""
    table = table.sort_values(ID_COLUMN, kind="stable").set_index(ID_COLUMN)
    features = table.drop(columns=LABEL_COLUMN).astype(float)
    non_finite = (~np.isfinite(features.to_numpy())).sum(axis=0)
    dropped = {c: int(n) for c, n in zip(features.columns, non_finite, strict=True) if n}
    if len(dropped) == features.shape[1]:
        raise ValueError(f"{name}: every feature column has non-finite values: {dropped}")
    return Design(name, features.drop(columns=list(dropped)),
                  table[LABEL_COLUMN].astype(int), dropped)


def load_design(layout: Layout, name: str) -> Design:
    """The design matrix of a family, or of ``initial`` (module docstring)."""
    if name == INITIAL:
        columns = [ID_COLUMN, LABEL_COLUMN, *INITIAL_STATE_COLUMNS]
        table = pq.read_table(layout.steps, columns=columns).to_pandas()
    else:
        table = pq.read_table(layout.features(name)).to_pandas()
    return finite_design(name, table)


def evaluation_record(evaluation: Evaluation) -> dict[str, Any]:
    """``{"metrics": {8 metrics}, "folds": {"fold_0": {8 metrics}, ...}}`` for a metrics
    file (DVC reads the nested numbers)."""
    folds = {
        f"fold_{int(row['fold'])}": {name: float(row[name]) for name in METRIC_NAMES}
        for _, row in evaluation.fold_metrics.iterrows()
    }
    return {"metrics": {name: float(evaluation.metrics[name]) for name in METRIC_NAMES},
            "folds": folds}


@dataclass(frozen=True)
class AblationResults:
    """The ablate@<family> results of several families, combined: ``metrics`` (``k``,
    ``selection``, ``families.<family>.<arm>`` → 8 metrics), ``details`` (per family), and the
    ``oof`` and ``roc`` tables of every family (a ``family`` column each)."""

    metrics: dict[str, Any]
    details: dict[str, Any]
    oof: pd.DataFrame
    roc: pd.DataFrame


def load_importance(layout: Layout, families: Sequence[str]) -> dict[str, Any]:
    """The importance@<family> records of ``families`` as one: ``methods``, ``top_k``,
    ``cv_metrics`` per family and the tidy ``features``, ``by_series`` and ``top`` rows of every
    family (each row names its ``family``)."""
    records = [read_json(layout.importance(family)) for family in families]
    return {"methods": records[0]["methods"], "top_k": records[0]["top_k"],
            "cv_metrics": {r["family"]: r["cv_metrics"] for r in records},
            **{key: [row for r in records for row in r[key]] for key in IMPORTANCE_TABLES}}


def load_ablation(layout: Layout, families: Sequence[str]) -> AblationResults:
    """The ablate@<family> files of ``families`` combined (:class:`AblationResults`)."""
    metrics = [read_json(layout.ablation_metrics(family)) for family in families]
    return AblationResults(
        metrics={"k": metrics[0]["k"], "selection": metrics[0]["selection"],
                 "families": {m["family"]: m["arms"] for m in metrics}},
        details={family: read_json(layout.ablation_details(family)) for family in families},
        oof=pd.concat([pd.read_csv(layout.ablation_oof(f)) for f in families],
                      ignore_index=True),
        roc=pd.concat([pd.read_csv(layout.ablation_roc(f)) for f in families],
                      ignore_index=True))


def load_tuning(layout: Layout, families: Sequence[str]) -> dict[str, Any]:
    """The tune@<family> records of ``families`` as one: the settings (``n_trials``,
    ``scoring``, ``inner_splits``), ``skipped`` (and its ``reason``) and, when not skipped,
    ``families.<family>`` → that family's ``result``."""
    records = [read_json(layout.tuning(family)) for family in families]
    combined = {key: value for key, value in records[0].items()
                if key not in ("family", "result")}
    if not combined["skipped"]:
        combined["families"] = {r["family"]: r["result"] for r in records}
    return combined


def write_csv(table: pd.DataFrame, path: Path) -> None:
    """Write ``table`` without its index, floats round-tripping (``repr`` precision)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    table.to_csv(path, index=False, lineterminator="\n")


def read_json(path: Path) -> Any:
    """The parsed JSON file at ``path``."""
    return json.loads(path.read_text())


def read_optional_json(path: Path) -> Mapping[str, Any] | None:
    """The parsed JSON file at ``path``, or ``None`` when it does not exist."""
    return read_json(path) if path.is_file() else None


def shap_table(shap_values: pd.DataFrame, X: pd.DataFrame) -> pd.DataFrame:
    """Tidy SHAP values for a summary plot: one row per (explained step, feature) with
    ``row_id``, ``feature``, ``shap`` (stable class) and the feature's ``value``."""
    def tidy(wide: pd.DataFrame, value_name: str) -> pd.DataFrame:
        return wide.rename_axis("row_id").reset_index().melt(
            id_vars="row_id", var_name="feature", value_name=value_name)

    return tidy(shap_values, "shap").merge(
        tidy(X.loc[shap_values.index, shap_values.columns], "value"),
        on=["row_id", "feature"], how="left", validate="one_to_one")
