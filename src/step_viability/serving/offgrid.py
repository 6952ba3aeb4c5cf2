"""The served champion on continuous states: its answers to the held-out steps, the steps
its visible-fall rule answers, the share it refuses as out of its domain, and its latency
on held-out against grid steps (docs/holdout.md).

**Answers.** Every held-out step goes through ``StepClassifier.answer_step``, the call of
the robot, the pyfunc and (by the export's check) the C code: ``p_stable``, ``stable`` at
the registered threshold, ``in_domain`` and the domain's first broken bound, and the
visible fall the rule names (``serving.falls``), if any. A step whose features are
undefined (a ``StepInputError``) is kept as ``undefined``.

**Visible falls** are the steps the rule answers ``stable: false`` by itself; the
classifier never saw such steps (the balanced set holds none), so they are counted apart:
the rule's accuracy on them is the share that the PSV labelled unstable,
n_unstable / n_falls, with its exact (Clopper–Pearson) 95% interval.

**Refusals.** Of the held-out steps that do not visibly fall, the share answered
``in_domain: false``,

    refusal share = #{i : not in_domain_i} / #{i : no visible fall},

with its exact 95% interval, and the bounds broken. The domain (``serving.domain``) must not
refuse legitimate off-grid states: the target is ≤ 1%.

**The models** (:func:`predictions_off_grid`): the forests of the feature families and of
the initial-state baseline as the train stage saved them, the top-k forest of every
importance method and the PCA-k forest of the champion's family, each refit on the whole
balanced set (the ablate stage keeps no arm models; top-k = the full-data ranking of the
importance stage, as the champion's refit), and the champion as served (``p_stable`` of its
answer, 0 outside the domain). Every model is scored on the same held-out steps, those
without a visible fall whose features every model can compute, and at the same threshold,
the champion's registered operating point t*: a step is predicted stable iff p_stable > t*.

**The visible-fall hook.** The served rule lives in ``serving.falls``; the answers are read
through its hook ``serving.falls.answered_fall`` (the bound crossed, ``""`` for none), which
gives ``""`` for every step of a classifier without the rule (``StepClassifier.falls`` is
``None``): then no step is set apart and the rule's accuracy is reported as not available
(``fall_summary``'s ``rule_served``).

The latency on held-out against grid steps is a measurement, not a result: it is
``benchmarks/holdout_latency.py`` (``serving.latency.paired_latency``).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import pandas as pd

from step_viability.features.extract import plan_family
from step_viability.features.params import INITIAL, FeaturesParams
from step_viability.modeling.cross_validation import stable_probability
from step_viability.modeling.design import Design, load_design
from step_viability.modeling.estimators import make_forest, make_pca_forest
from step_viability.modeling.offgrid import HeldOutSet, family_matrix, initial_matrix
from step_viability.modeling.params import ModelingParams
from step_viability.modeling.results import load_ablation, load_importance
from step_viability.paths import PathTable
from step_viability.persistence import load_model
from step_viability.serving.artifact import ChampionManifest
from step_viability.serving.classifier import StepClassifier, StepInputError
from step_viability.serving.falls import answered_fall
from step_viability.serving.selection import ALL_FEATURES
from step_viability.stats import clopper_pearson

CHAMPION = "champion"

ANSWER_COLUMNS = ("p_stable", "stable", "in_domain", "domain_bound", "visible_fall",
                  "undefined")


def fall_rule_served(classifier: StepClassifier) -> bool:
    """Whether ``classifier`` applies the served visible-fall rule (``serving.falls``): its
    ``falls`` rule is set."""
    return classifier.falls is not None


def served_answers(classifier: StepClassifier,
                   steps: Sequence[Mapping[str, np.ndarray]]) -> pd.DataFrame:
    """One row per step (:data:`ANSWER_COLUMNS`): the classifier's answer, the name of the
    first domain bound broken (``""`` in the domain), the visible fall (``""``: none) and
    whether its features were undefined (then not answered: p 0, not stable)."""
    names = classifier.domain.bound_names()
    rows = []
    for step in steps:
        try:
            answer = classifier.answer_step(step)
        except StepInputError:
            rows.append((0.0, False, True, "", "", True))
            continue
        bound = names[answer.first_bound] if answer.first_bound >= 0 else ""
        rows.append((answer.p_stable, answer.stable, answer.in_domain, bound,
                     answered_fall(answer), False))
    return pd.DataFrame(rows, columns=list(ANSWER_COLUMNS))


def fall_summary(answers: pd.DataFrame, held_out: HeldOutSet,
                 rule_served: bool) -> dict[str, Any]:
    """The steps of ``held_out`` the rule answers (``answers.visible_fall``, one row per
    step, not empty): how many, per bound, per class and, when the labels carry causes, per
    cause of the unstable ones; the rule's accuracy (module docstring); and ``rule_served``,
    whether the served classifier applies the rule at all (:func:`fall_rule_served`)."""
    falls = answers["visible_fall"].to_numpy() != ""
    n, n_unstable = int(falls.sum()), int(np.sum(falls & (held_out.y == 0)))
    return {
        "rule_served": rule_served,
        "n": n,
        "per_bound": dict(sorted(Counter(answers.loc[falls, "visible_fall"]).items())),
        "n_unstable": n_unstable,
        "n_stable": n - n_unstable,
        "unstable_causes": held_out.subset(falls).unstable_causes(),
        "rule_accuracy": n_unstable / n if n else None,
        "rule_accuracy_ci95": clopper_pearson(n_unstable, n) if n else None,
    }


def refusal_summary(answers: pd.DataFrame) -> dict[str, Any]:
    """The share of the steps without a visible fall that the classifier refuses as out of
    its domain (module docstring), with the bounds they broke."""
    considered = answers[answers["visible_fall"] == ""]
    refused = ~considered["in_domain"].to_numpy(dtype=bool)
    n, k = len(considered), int(refused.sum())
    return {
        "n": n,
        "n_refused": k,
        "share": k / n if n else None,
        "share_ci95": clopper_pearson(k, n) if n else None,
        "bounds": dict(sorted(Counter(considered.loc[refused, "domain_bound"]).items())),
        "n_undefined": int(considered["undefined"].sum()),
    }


@dataclass(frozen=True, eq=False)
class Prediction:
    """One model off the grid: its out-of-fold table (``y_true``, ``p_stable``) on the
    balanced grid steps and its ``p_stable`` on the scored held-out steps."""

    oof: pd.DataFrame
    p_stable: np.ndarray


def scored_rows(held_out: HeldOutSet, answers: pd.DataFrame,
                matrices: Mapping[str, pd.DataFrame], designs: Mapping[str, Design]) -> np.ndarray:
    """The held-out rows every model is scored on: no visible fall, features defined for
    the champion and finite in every column each model reads."""
    keep = (answers["visible_fall"].to_numpy() == "") & ~answers["undefined"].to_numpy(bool)
    for name, design in designs.items():
        keep &= np.isfinite(matrices[name][list(design.X.columns)].to_numpy()).all(axis=1)
    return np.flatnonzero(keep)


def held_out_probability(estimator: Any, X: pd.DataFrame) -> np.ndarray:
    """``cross_validation.stable_probability`` of ``estimator`` on the rows ``X``; empty when
    no held-out row is scored (every one set apart), where scikit-learn would refuse."""
    return stable_probability(estimator, X) if len(X) else np.zeros(0)


def predictions_off_grid(layout: PathTable, features: FeaturesParams, modeling: ModelingParams,
                         held_out: HeldOutSet, answers: pd.DataFrame,
                         manifest: ChampionManifest,
                         n_jobs: int = 1) -> tuple[np.ndarray, dict[str, Prediction]]:
    """The scored rows (:func:`scored_rows`) and every model's :class:`Prediction` on them
    (module docstring), by name: the families, ``initial``, ``<family>/top-<method>`` and
    ``<family>/pca`` of the champion's family, and ``champion`` (``answers``' p_stable)."""
    families = list(features.families)
    matrices = {family: family_matrix(plan_family(features, family), held_out)
                for family in families}
    matrices[INITIAL] = initial_matrix(held_out)
    designs = {name: load_design(layout, name) for name in [*families, INITIAL]}
    rows = scored_rows(held_out, answers, matrices, designs)

    def inputs(name: str, columns: Sequence[str] | None = None) -> pd.DataFrame:
        return matrices[name].iloc[rows][list(columns or designs[name].X.columns)]

    out = {name: Prediction(pd.read_csv(layout.oof(name)),
                            held_out_probability(load_model(layout.model(name)), inputs(name)))
           for name in [*families, INITIAL]}
    family, k = manifest.family, modeling.ablation.k
    design = designs[family]
    ranking = pd.DataFrame(load_importance(layout, [family])["features"])
    arms = load_ablation(layout, [family]).oof
    for method in modeling.ablation.methods:
        top = ranking[(ranking["method"] == method) & (ranking["rank"] <= k)]
        chosen = list(top.sort_values("rank")["feature"])
        forest = make_forest(modeling.model, n_jobs).fit(design.X[chosen], design.y)
        out[f"{family}/top-{method}"] = Prediction(
            arms[arms["arm"] == method], held_out_probability(forest, inputs(family, chosen)))
    pca = make_pca_forest(modeling.model, k, n_jobs).fit(design.X, design.y)
    out[f"{family}/pca"] = Prediction(arms[arms["arm"] == "pca"],
                                      held_out_probability(pca, inputs(family)))
    champion_oof = (out[family].oof if manifest.method == ALL_FEATURES
                    else arms[arms["arm"] == manifest.method])
    out[CHAMPION] = Prediction(champion_oof, answers["p_stable"].to_numpy()[rows])
    return rows, out
