"""The result files of the per-family importance, ablate and tune stages read back, several
families combined into one record: what the report shows and the champion is chosen from
(paths: ``step_viability.paths.PathTable``)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import pandas as pd

from step_viability.paths import PathTable
from step_viability.workspace import read_json

IMPORTANCE_TABLES = ("features", "by_series", "top")


@dataclass(frozen=True)
class AblationResults:
    """The ablate@<family> results of several families, combined: ``metrics`` (``k``,
    ``selection``, ``families.<family>.<arm>`` → 8 metrics), ``details`` (per family), and the
    ``oof`` and ``roc`` tables of every family (a ``family`` column each)."""

    metrics: dict[str, Any]
    details: dict[str, Any]
    oof: pd.DataFrame
    roc: pd.DataFrame


def load_importance(layout: PathTable, families: Sequence[str]) -> dict[str, Any]:
    """The importance@<family> records of ``families`` as one: ``methods``, ``top_k``,
    ``cv_metrics`` per family and the tidy ``features``, ``by_series`` and ``top`` rows of every
    family (each row names its ``family``)."""
    records = [read_json(layout.importance(family)) for family in families]
    return {"methods": records[0]["methods"], "top_k": records[0]["top_k"],
            "cv_metrics": {r["family"]: r["cv_metrics"] for r in records},
            **{key: [row for r in records for row in r[key]] for key in IMPORTANCE_TABLES}}


def load_ablation(layout: PathTable, families: Sequence[str]) -> AblationResults:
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


def load_tuning(layout: PathTable, families: Sequence[str]) -> dict[str, Any]:
    """The tune@<family> records of ``families`` as one: the settings (``n_trials``,
    ``scoring``, ``inner_splits``), ``skipped`` (and its ``reason``) and, when not skipped,
    ``families.<family>`` → that family's ``result``."""
    records = [read_json(layout.tuning(family)) for family in families]
    combined = {key: value for key, value in records[0].items()
                if key not in ("family", "result")}
    if not combined["skipped"]:
        combined["families"] = {r["family"]: r["result"] for r in records}
    return combined
