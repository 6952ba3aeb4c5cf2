"""Building the champion from the modeling stages' results: the candidates, the chosen
forest refitted on every row, its manifest and domain (the robot's physical bounds and the
envelope of the training steps' features), its visible-fall rule (the PSV's bounds, with the
tolerances of the stable balanced steps, certified plans), the planned steps it is measured on,
and the candidates' latencies for ``rule: latency_budget``. The artifact it produces is
``serving.artifact``."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
from pydantic import BaseModel
from sklearn.ensemble import RandomForestClassifier

from step_viability.digest import file_sha256
from step_viability.features.extract import ExtractionPlan, extract
from step_viability.features.params import FeaturesParams
from step_viability.modeling.design import load_design
from step_viability.modeling.estimators import make_forest
from step_viability.modeling.params import ModelingParams
from step_viability.modeling.results import load_ablation, load_importance
from step_viability.robot.parameters import RABBIT, RobotParameters
from step_viability.serving.artifact import ChampionManifest, champion_plan
from step_viability.serving.domain import Envelope, StepDomain, physical_bounds
from step_viability.serving.falls import (
    COM_HEIGHT_SERIES,
    TRUNK_SERIES,
    FallRule,
    certified_rule,
)
from step_viability.serving.latency import timings_ms
from step_viability.serving.params import ChampionParams
from step_viability.serving.selection import ALL_FEATURES, Candidate
from step_viability.workspace import Layout


def load_candidates(layout: Layout, features: FeaturesParams,
                    modeling: ModelingParams) -> list[Candidate]:
    """Every candidate of ``serving.selection``, in tie-break order: per family of
    ``features.families``, the full-family forest (reports/oof/<family>.csv) then each
    method's top-k (reports/ablation/<family>/oof.csv and details.json; features: the
    method's full-data top-k of reports/importance/<family>/importance.json)."""
    families = list(features.families)
    ranking = pd.DataFrame(load_importance(layout, families)["features"])
    ablation = load_ablation(layout, families)
    ablation_oof, details = ablation.oof, ablation.details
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


def training_domain(plan: ExtractionPlan, steps: Sequence[Mapping[str, np.ndarray]],
                    margin: float, robot: RobotParameters = RABBIT) -> StepDomain:
    """The domain of a classifier computing ``plan`` (``serving.domain``): the physical
    bounds of ``robot`` on ``plan.series`` and the envelope of ``plan.columns`` over
    ``steps`` (the balanced training steps, their features computed as the served
    classifier computes them), widened by ``margin``."""
    X = np.array([extract(plan, np.stack([step[s] for s in plan.series]))[0] for step in steps])
    bounds, reaches = physical_bounds(robot, plan.series)
    return StepDomain(plan.series, bounds, reaches, Envelope.of(plan.columns, X, margin))


def certified_plans(steps_path: Path,
                    series: Sequence[str] = (TRUNK_SERIES, COM_HEIGHT_SERIES)
                    ) -> Iterator[dict[str, np.ndarray]]:
    """``{series: samples}`` of every certified plan of the step table ``steps_path`` (its
    stable rows, ``label`` 1), as views of one array per series (no Python list per
    sample)."""
    # dataset.schema's label column, 1 for stable (this layer does not import the dataset's)
    table = pq.read_table(steps_path, columns=["label", *series], filters=[("label", "==", 1)])
    flat = []
    for s in series:
        column = table[s].combine_chunks()
        flat.append((s, column.values.to_numpy(zero_copy_only=False),
                     column.offsets.to_numpy()))
    for i in range(table.num_rows):
        plan = {s: values[offsets[i]:offsets[i + 1]] for s, values, offsets in flat}
        empty = [s for s, x in plan.items() if x.size == 0]
        if empty:
            raise ValueError(f"{steps_path}: a stable row without samples of {empty}")
        yield plan


def fall_rule(steps_path: Path, trunk_range: tuple[float, float],
              min_com_height: float) -> FallRule:
    """The visible-fall rule of the served model (``serving.falls``): the PSV's
    ``trunk_range`` and ``min_com_height`` with the largest excess over them of any
    certified plan of the balanced set ``steps_path`` (``data/steps.parquet``, its stable
    rows) as tolerances."""
    return certified_rule(certified_plans(steps_path), trunk_range, min_com_height)


def champion_manifest(candidate: Candidate, features: FeaturesParams,
                  operating_point: dict[str, float], settings: ChampionParams,
                  steps: Sequence[Mapping[str, np.ndarray]],
                  falls: FallRule | None) -> ChampionManifest:
    """The manifest of ``candidate``: its family's entries, the series, its operating point,
    its :func:`training_domain` over ``steps`` (the steps it was fitted on) and the fall rule
    ``falls`` (``None``: off)."""
    entries = tuple(features.family(candidate.family))
    plan = champion_plan(features.series, candidate.family, entries, candidate.features)
    return ChampionManifest(candidate=candidate.name, family=candidate.family,
                        method=candidate.method, series=tuple(features.series), entries=entries,
                        columns=candidate.features, threshold=operating_point["threshold"],
                        min_samples=settings.min_samples, max_samples=settings.max_samples,
                        operating_point=operating_point,
                        domain=training_domain(plan, steps, settings.envelope_margin),
                        fall_rule=falls)


def raw_steps(steps_path: Path, series: Sequence[str]) -> list[dict[str, np.ndarray]]:
    """The planned steps of a step table (``data/steps.parquet`` or ``data/labels.parquet``,
    failed rows skipped) as ``{series: samples}``, the served model's input."""
    table = pq.read_table(steps_path, columns=["status", *series])
    keep = np.array(table["status"].to_pylist()) != "failed"
    columns = {s: table[s].to_pylist() for s in series}
    return [{s: np.asarray(columns[s][i], dtype=np.float64) for s in series}
            for i in np.flatnonzero(keep)]


def candidate_p99(layout: Layout, candidates: Sequence[Candidate], features: FeaturesParams,
                  modeling: ModelingParams, settings: ChampionParams,
                  steps: Sequence[Mapping[str, np.ndarray]],
                  falls: FallRule | None) -> dict[str, float]:
    """Single-step p99 [ms] of every candidate's fast path (for ``rule: latency_budget``),
    with the fall rule ``falls`` as served."""
    p99 = {}
    for candidate in candidates:
        forest = fit_candidate(layout, candidate, modeling)
        manifest = champion_manifest(candidate, features, {"threshold": 0.5}, settings, steps,
                                     falls)
        times = timings_ms(manifest.classifier(forest).predict_step, steps,
                           settings.latency_calls, settings.latency_seed)
        p99[candidate.name] = float(np.percentile(times, 99))
    return p99


def check_step_lengths(steps: Sequence[Mapping[str, np.ndarray]], settings: ChampionParams,
                       where: Path) -> None:
    """Raise ``ValueError`` naming ``champion.min_samples``/``max_samples`` when a step of
    ``where`` is outside them (before anything is fitted)."""
    lengths = [len(next(iter(step.values()))) for step in steps]
    if not lengths:
        raise ValueError(f"{where}: no decided step to build the champion from")
    if min(lengths) < settings.min_samples or max(lengths) > settings.max_samples:
        raise ValueError(
            f"{where} has steps of {min(lengths)} to {max(lengths)} samples, outside "
            f"champion.min_samples ({settings.min_samples}) .. champion.max_samples "
            f"({settings.max_samples})")


def provenance(layout: Layout, candidate: Candidate, point: Mapping[str, float],
               hashed_params: Mapping[str, BaseModel], rule: str) -> dict[str, str]:
    """The version tags that say where the champion comes from: rule, candidate, features,
    hashes of the balanced steps, of the family's feature table and of ``hashed_params``
    (sorted JSON), and the operating point."""
    params_json = json.dumps({k: v.model_dump(mode="json") for k, v in hashed_params.items()},
                             sort_keys=True)
    return {"selection_rule": rule, "candidate": candidate.name,
            "features": ",".join(candidate.features), "sensors": ",".join(candidate.sensors),
            "dataset_sha256": file_sha256(layout.steps),
            "features_sha256": file_sha256(layout.features(candidate.family)),
            "params_sha256": hashlib.sha256(params_json.encode()).hexdigest(),
            "threshold": f"{point['threshold']:.6g}",
            "oof_specificity": f"{point['specificity']:.6g}",
            "oof_recall": f"{point['recall']:.6g}", "oof_roc_auc": f"{point['roc_auc']:.6g}"}
