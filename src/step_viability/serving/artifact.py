"""The champion's artifact directory (``models/champion/``), which the served model and the
C export are built from.

``champion.json`` (:class:`ChampionManifest`, a pydantic model dumped as it is: the family's
feature entries, the ``features.params.FeatureEntry`` models of params.yaml, the forest's input
columns, the series, the threshold, the accepted step lengths, the operating point, the
domain: physical bounds and training envelope, ``serving.domain``, and the visible-fall rule,
``serving.falls``) and ``forest.skops`` (the scikit-learn forest, byte-reproducible).
:func:`load_classifier` rebuilds the served classifier from them; an artifact written before
the domain or the fall rule existed is refused. A light
module: the served model imports it, so it needs nothing beyond the features, the flat
forest, pydantic and skops (no solver, no Dask, no Optuna); :data:`SERVED_SOURCES` lists the
package files the served model carries.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Annotated, Any

from pydantic import BaseModel, BeforeValidator, ConfigDict, PlainSerializer, ValidationError
from sklearn.ensemble import RandomForestClassifier

import step_viability
from step_viability.digest import files_sha256
from step_viability.features.extract import ExtractionPlan, plan_family
from step_viability.features.params import FeatureEntry, FeaturesParams
from step_viability.persistence import load_model, save_model
from step_viability.serving.classifier import StepClassifier
from step_viability.serving.domain import StepDomain
from step_viability.serving.falls import FallRule
from step_viability.serving.forest import flatten_forest

MANIFEST_FILE = "champion.json"
# The name of the artifact directory in the logged pyfunc.
CHAMPION_ARTIFACT = "champion"
FOREST_FILE = "forest.skops"
# What the served model imports, relative to the package directory.
SERVED_SOURCES = ("__init__.py", "digest.py", "persistence.py", "section.py", "features",
                  "serving/__init__.py",
                  "serving/artifact.py", "serving/classifier.py", "serving/domain.py",
                  "serving/falls.py", "serving/forest.py", "serving/messages.py",
                  "serving/pyfunc_model.py")


def champion_plan(series: Sequence[str], family: str, entries: Sequence[FeatureEntry],
                  columns: Sequence[str]) -> ExtractionPlan:
    """The features of ``columns`` of ``family`` (its feature ``entries``) over ``series``."""
    config = FeaturesParams(series=list(series), families={family: list(entries)})
    return plan_family(config, family).select(columns)


def _domain(value: Any) -> Any:
    return StepDomain.from_json(value) if isinstance(value, Mapping) else value


# In champion.json as StepDomain.to_json writes it.
DomainField = Annotated[StepDomain, BeforeValidator(_domain),
                        PlainSerializer(StepDomain.to_json, return_type=dict[str, Any])]


def _fall_rule(value: Any) -> Any:
    return FallRule.from_json(value) if isinstance(value, Mapping) else value


# In champion.json as FallRule.to_json writes it (null: the rule is off, champion.fall_rule).
FallRuleField = Annotated[FallRule, BeforeValidator(_fall_rule),
                          PlainSerializer(FallRule.to_json, return_type=dict[str, Any])]


class ChampionManifest(BaseModel):
    """What the served model needs besides the forest (``champion.json``, this model's
    ``model_dump``): the family's feature ``entries`` as params.yaml gives them and the
    forest's input ``columns``, the input ``series``, the decision ``threshold``, the accepted
    step lengths, the out-of-fold ``operating_point`` (the metrics and ``n_false_stable``),
    the ``domain`` and the visible-fall rule ``fall_rule`` (``None``: off)."""

    model_config = ConfigDict(extra="forbid", frozen=True, arbitrary_types_allowed=True)

    candidate: str
    family: str
    method: str
    series: tuple[str, ...]
    entries: tuple[FeatureEntry, ...]
    columns: tuple[str, ...]
    threshold: float
    min_samples: int
    max_samples: int
    operating_point: dict[str, int | float]
    domain: DomainField
    fall_rule: FallRuleField | None

    def classifier(self, forest: RandomForestClassifier) -> StepClassifier:
        """The served classifier: the columns' plan, ``forest`` flattened, the domain, the
        fall rule."""
        plan = champion_plan(self.series, self.family, self.entries, self.columns)
        return StepClassifier(plan, flatten_forest(forest), self.threshold, self.min_samples,
                              self.max_samples, self.domain, self.fall_rule)


def save_champion(manifest: ChampionManifest, forest: RandomForestClassifier,
                  directory: Path) -> None:
    """Write ``champion.json`` (the manifest's ``model_dump``, sorted keys) and ``forest.skops``
    into ``directory``."""
    directory.mkdir(parents=True, exist_ok=True)
    text = json.dumps(manifest.model_dump(), indent=2, sort_keys=True)
    (directory / MANIFEST_FILE).write_text(text + "\n")
    save_model(forest, directory / FOREST_FILE)


def load_champion(directory: Path) -> tuple[ChampionManifest, RandomForestClassifier]:
    """The manifest and the scikit-learn forest of an artifact directory; ``ValueError`` naming
    the directory for an artifact without a ``domain`` or a ``fall_rule`` (written before the
    domain check or the fall rule: register the champion again)."""
    data = json.loads((directory / MANIFEST_FILE).read_text())
    for key, what in (("domain", "the physical bounds and the training envelope the served "
                                 "model checks every step against"),
                      ("fall_rule", "the PSV bounds and tolerances by which a step visibly "
                                    "falls; null when champion.fall_rule is off")):
        if key not in data:
            raise ValueError(
                f"{directory}: {MANIFEST_FILE} has no {key!r} ({what}): it was written before "
                f"the {key.replace('_', ' ')} existed; rerun the register stage (dvc repro "
                "register)")
    try:
        manifest = ChampionManifest.model_validate(data)
    except ValidationError as error:
        raise ValueError(f"{directory}: {error}") from None
    return manifest, load_model(directory / FOREST_FILE)


def load_classifier(directory: Path) -> StepClassifier:
    """The served classifier of an artifact directory written by :func:`save_champion`."""
    manifest, forest = load_champion(directory)
    return manifest.classifier(forest)


def served_files() -> list[Path]:
    """The ``.py`` files of :data:`SERVED_SOURCES`, sorted."""
    package = Path(step_viability.__file__).parent
    files: list[Path] = []
    for entry in map(package.joinpath, SERVED_SOURCES):
        files += sorted(entry.rglob("*.py")) if entry.is_dir() else [entry]
    return sorted(files)


def artifact_digest(directory: Path, names: Sequence[str] = (MANIFEST_FILE, FOREST_FILE)) -> str:
    """SHA-256 over the artifact's files and :func:`served_files` (the code the served model
    carries): the champion's identity in the registry."""
    package = Path(step_viability.__file__).parent
    return files_sha256([*((name, directory / name) for name in names),
                         *((p.relative_to(package).as_posix(), p) for p in served_files())])


