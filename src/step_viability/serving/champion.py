"""The champion as files: the candidates read from the modeling stages' results, the chosen
forest refitted on every row, and the artifact directory the served model and the C export
are built from.

Artifact (``models/champion/``): ``champion.json`` (:class:`ChampionSpec`: the family's
feature entries, the forest's input columns, the series, the threshold and the
operating point) and ``forest.skops`` (the scikit-learn forest, byte-reproducible). The
served classifier is rebuilt from them by :func:`load_classifier`.
"""

from __future__ import annotations

import hashlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
from sklearn.ensemble import RandomForestClassifier

import step_viability
from step_viability.features.extract import plan_family
from step_viability.features.spec import FeatureEntry, FeaturesConfig
from step_viability.modeling import make_forest
from step_viability.modeling.spec import ModelingParams
from step_viability.report.results import (
    Layout,
    load_design,
    load_model,
    read_json,
    save_model,
    write_json,
)
from step_viability.serving.classifier import StepClassifier
from step_viability.serving.forest import flatten_forest
from step_viability.serving.latency import timings_ms
from step_viability.serving.selection import ALL_FEATURES, Candidate
from step_viability.serving.spec import ChampionParams

SPEC_FILE = "champion.json"
FOREST_FILE = "forest.skops"


def load_candidates(layout: Layout, features: FeaturesConfig,
                    modeling: ModelingParams) -> list[Candidate]:
    """Every candidate of ``serving.selection``, in tie-break order: per family of
    ``features.families``, the full-family forest (reports/oof/<family>.csv) then each
    method's top-k (reports/ablation/oof.csv and details.json; features: the method's
    full-data top-k of reports/importance/importance.json)."""
    ranking = pd.DataFrame(read_json(layout.importance)["features"])
    ablation_oof = pd.read_csv(layout.ablation_oof)
    details = read_json(layout.ablation_details)
    k = modeling.ablation.k
    candidates = []
    for family in features.families:
        design = load_design(layout, family)
        oof = pd.read_csv(layout.oof(family))
        candidates.append(Candidate(family, ALL_FEATURES, tuple(design.X.columns), oof))
        for method in modeling.ablation.methods:
            top = ranking[(ranking["family"] == family) & (ranking["method"] == method)
                          & (ranking["rank"] <= k)].sort_values("rank")
            arm = ablation_oof[(ablation_oof["family"] == family) & (ablation_oof["arm"] == method)]
            if len(top) != k or arm.empty:
                raise ValueError(f"{family}/{method}: the importance and ablate results do not "
                                 f"hold its top-{k}; rerun those stages")
            folds = tuple(tuple(f) for f in details[family]["arms"][method]["features"])
            candidates.append(Candidate(family, method, tuple(top["feature"]),
                                        arm.reset_index(drop=True), folds))
    return candidates


def fit_candidate(layout: Layout, candidate: Candidate, modeling: ModelingParams,
                  n_jobs: int = 1) -> RandomForestClassifier:
    """The candidate's forest (``model`` parameters) fitted on every balanced step."""
    design = load_design(layout, candidate.family)
    X = design.X[list(candidate.features)].to_numpy()
    forest = make_forest(modeling.model, n_jobs).fit(X, design.y.to_numpy())
    return forest.set_params(n_jobs=None)  # saved with the forest: keep the machine out


@dataclass(frozen=True)
class ChampionSpec:
    """What the served model needs besides the forest (``champion.json``)."""

    candidate: str
    family: str
    method: str
    series: tuple[str, ...]
    entries: tuple[dict[str, Any], ...]
    columns: tuple[str, ...]
    threshold: float
    min_samples: int
    operating_point: dict[str, float]

    def classifier(self, forest: RandomForestClassifier) -> StepClassifier:
        config = FeaturesConfig(series=list(self.series), families={
            self.family: [FeatureEntry.model_validate(e) for e in self.entries]})
        plan = plan_family(config, self.family).select(self.columns)
        return StepClassifier(plan, flatten_forest(forest), self.threshold, self.min_samples)

    def to_json(self) -> dict[str, Any]:
        return {"candidate": self.candidate, "family": self.family, "method": self.method,
                "series": list(self.series), "entries": list(self.entries),
                "columns": list(self.columns), "threshold": self.threshold,
                "min_samples": self.min_samples, "operating_point": self.operating_point}

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> ChampionSpec:
        return cls(**{**data, "series": tuple(data["series"]),
                      "entries": tuple(data["entries"]), "columns": tuple(data["columns"])})


def champion_spec(candidate: Candidate, features: FeaturesConfig,
                  operating_point: dict[str, float], min_samples: int) -> ChampionSpec:
    entries = tuple(e.model_dump(mode="json") for e in features.family(candidate.family))
    return ChampionSpec(candidate.name, candidate.family, candidate.method,
                        tuple(features.series), entries, candidate.features,
                        operating_point["threshold"], min_samples, operating_point)


def save_champion(spec: ChampionSpec, forest: RandomForestClassifier, directory: Path) -> None:
    write_json(spec.to_json(), directory / SPEC_FILE)
    save_model(forest, directory / FOREST_FILE)


def load_champion(directory: Path) -> tuple[ChampionSpec, RandomForestClassifier]:
    return ChampionSpec.from_json(read_json(directory / SPEC_FILE)), load_model(
        directory / FOREST_FILE)


def load_classifier(directory: Path) -> StepClassifier:
    """The served classifier of an artifact directory written by :func:`save_champion`."""
    spec, forest = load_champion(directory)
    return spec.classifier(forest)


def artifact_digest(directory: Path, names: Sequence[str] = (SPEC_FILE, FOREST_FILE)) -> str:
    """SHA-256 over the artifact's files and the source of this package, which the served
    model carries: the champion's identity in the registry."""
    package = Path(step_viability.__file__).parent
    digest = hashlib.sha256()
    for path in [*(directory / name for name in names), *sorted(package.rglob("*.py"))]:
        label = path.name if path.parent == directory else path.relative_to(package).as_posix()
        digest.update(label.encode() + b"\0" + path.read_bytes() + b"\0")
    return digest.hexdigest()


def raw_steps(steps_path: Path, series: Sequence[str]) -> list[dict[str, np.ndarray]]:
    """The planned steps of a step table (``data/steps.parquet`` or ``data/labels.parquet``,
    failed rows skipped) as ``{series: samples}``, the served model's input."""
    table = pq.read_table(steps_path, columns=["status", *series])
    keep = np.array(table["status"].to_pylist()) != "failed"
    columns = {s: table[s].to_pylist() for s in series}
    return [{s: np.asarray(columns[s][i], dtype=np.float64) for s in series}
            for i in np.flatnonzero(keep)]


def candidate_p99(layout: Layout, candidates: Sequence[Candidate], features: FeaturesConfig,
                  modeling: ModelingParams, register: ChampionParams,
                  steps: Sequence[Mapping[str, np.ndarray]]) -> dict[str, float]:
    """Single-step p99 [ms] of every candidate's fast path (for ``rule: latency_budget``)."""
    p99 = {}
    for candidate in candidates:
        forest = fit_candidate(layout, candidate, modeling)
        spec = champion_spec(candidate, features, {"threshold": 0.5}, register.min_samples)
        times = timings_ms(spec.classifier(forest).predict_step, steps,
                           register.latency_calls, register.latency_seed)
        p99[candidate.name] = float(np.percentile(times, 99))
    return p99
