"""Stage register: choose the champion, refit it, profile it and register it in MLflow.

    python stages/register.py

Candidates and rule: ``champion:`` of params.yaml (docs/serving.md). Writes the artifact
models/champion/{champion.json,forest.skops} (champion.json holds the domain the served model
checks: the robot's physical bounds and the envelope of the balanced steps' features, widened
by ``champion.envelope_margin``; and, with ``champion.fall_rule``, the visible-fall rule:
``psv.trunk_range`` and ``psv.min_com_height`` with the largest excess over them of any
stable balanced step of data/steps.parquet as tolerances), reports/serving/champion.json
(DVC metrics: every candidate's out-of-fold ROC AUC, the champion, its operating point, the
fall rule),
reports/serving/example_request.json (a request body for the scoring server: the first
balanced step), reports/serving/latency.json (the latency profile; measured, so not cached,
which also keeps DVC's run cache from skipping the registration),
reports/serving/registry.json (name, version, alias, model URI) and
reports/serving/champion.png. MLflow: run ``register`` with the operating point, latency
and the fall rule's tolerances as metrics, the pyfunc (models-from-code) logged when its
artifact is new, registered as a version of ``champion.model_name`` with the alias
``champion.alias`` (``<alias>-<profile>`` for a profile other than quick), the profile name
and latency profile in the version's tags and description. In a DVC experiment
(``DVC_EXP_NAME`` set) the alias does not move: a new artifact becomes a version tagged
``dvc_exp_name`` and ``params_changed``, an existing version is left as it is
(docs/serving.md; ``python -m step_viability.serving.promote`` promotes explicitly).
"""

from __future__ import annotations

import os
from collections.abc import Sequence

import mlflow
import pandas as pd
from mlflow import MlflowClient

from step_viability.command_line import stage_parser
from step_viability.config import load_stage_params
from step_viability.modeling.metrics import roc_points
from step_viability.report.figures import champion_figure, save_png
from step_viability.serving.artifact import (
    FOREST_FILE,
    MANIFEST_FILE,
    artifact_digest,
    save_champion,
)
from step_viability.serving.champion import (
    candidate_p99,
    champion_manifest,
    check_step_lengths,
    fall_rule,
    fit_candidate,
    load_candidates,
    provenance,
    raw_steps,
)
from step_viability.serving.latency import (
    latency_profile,
    pyfunc_timings_ms,
    quantiles_ms,
    timings_ms,
)
from step_viability.serving.registry import (
    DIGEST_TAG,
    PROFILE_TAG,
    describe_version,
    latency_tags,
    load_served_model,
    log_served_model,
    model_uri,
    profile_alias,
    record_registration,
    register_version,
    version_with_digest,
)
from step_viability.serving.selection import operating_point, select_champion
from step_viability.tracking.git import git_commit
from step_viability.tracking.log import log_metrics
from step_viability.tracking.runs import DVC_EXP_NAME_ENV, stage_run
from step_viability.workspace import write_json


def main(argv: Sequence[str] | None = None) -> None:
    parser = stage_parser(__doc__)
    args = parser.parse_args(argv)
    params = load_stage_params(args.params)
    layout, settings, modeling = params.layout(args.root), params.champion, params.modeling
    champion_dir, serving_dir = layout.champion_dir, layout.serving_dir
    steps = raw_steps(layout.steps, params.features.series)
    try:
        check_step_lengths(steps, settings, layout.steps)
    except ValueError as error:
        parser.exit(2, f"error: {error}\n")

    tracked = {"champion": settings, "model": modeling.model, "ablation": modeling.ablation}
    with stage_run("register", params=tracked, record_path=layout.run_record("register")):
        falls = (fall_rule(layout.steps, params.psv.trunk_range, params.psv.min_com_height)
                 if settings.fall_rule else None)
        candidates = load_candidates(layout, params.features, modeling)
        p99 = (candidate_p99(layout, candidates, params.features, modeling, settings, steps,
                             falls) if settings.rule == "latency_budget" else None)
        selection = select_champion(candidates, settings, p99)
        champion = selection.champion
        point = operating_point(champion.oof["y_true"], champion.oof["p_stable"],
                                settings.target_specificity)
        forest = fit_candidate(layout, champion, modeling, args.n_jobs)
        manifest = champion_manifest(champion, params.features, point, settings, steps, falls)
        save_champion(manifest, forest, champion_dir)
        classifier = manifest.classifier(forest)
        origin = provenance(layout, champion, point, {
            "features": params.features, "model": modeling.model, "cv": modeling.cv,
            "importance": modeling.importance, "ablation": modeling.ablation,
            "champion": settings}, settings.rule)
        write_json({"rule": selection.rule, "champion": champion.name, "provenance": origin,
                    "folds_using_each_feature": champion.fold_agreement(modeling.cv.n_splits),
                    "n_folds": modeling.cv.n_splits,
                    "operating_point": point, "candidates": selection.table,
                    "fall_rule": None if falls is None else falls.to_json()},
                   layout.champion_record)
        example = [{s: steps[0][s].tolist() for s in manifest.series}]
        write_json({"dataframe_records": example}, serving_dir / "example_request.json")

        digest = artifact_digest(champion_dir)
        client = MlflowClient()
        experiment = os.environ.get(DVC_EXP_NAME_ENV)
        version = existing = version_with_digest(client, settings.model_name, digest,
                                                 params.profile)
        if existing is None:
            info = log_served_model(champion_dir, manifest.series, pd.DataFrame(example))
            version = register_version(client, info.model_uri, settings.model_name,
                                       {**origin, PROFILE_TAG: params.profile,
                                        DIGEST_TAG: digest})

        times = timings_ms(classifier.predict_step, steps, settings.latency_calls,
                           settings.latency_seed)
        served = load_served_model(model_uri(version.name, version=version.version))
        pyfunc_times = pyfunc_timings_ms(served, steps, settings.latency_calls,
                                         settings.latency_seed)
        profile = {**latency_profile(classifier, steps, times, settings.latency_batch,
                                     settings.latency_seed),
                   **quantiles_ms(pyfunc_times, "pyfunc_"),
                   "forest_skops_bytes": (champion_dir / FOREST_FILE).stat().st_size,
                   "flat_forest_bytes": classifier.forest.nbytes,
                   "n_trees": classifier.forest.n_trees, "n_nodes": classifier.forest.n_nodes,
                   "load_average_1min": os.getloadavg()[0]}  # the machine is shared
        alias = profile_alias(settings.alias, params.profile)
        tags = {**origin, PROFILE_TAG: params.profile,
                "git_commit": git_commit(layout.root) or "unknown",
                **latency_tags(profile), DIGEST_TAG: digest}
        version, alias = record_registration(
            client, version, new=existing is None, alias=alias, experiment=experiment,
            tags=tags, workspace=layout.root,
            description=lambda t: describe_version(manifest.candidate, t, point, profile))
        write_json(profile, serving_dir / "latency.json")
        save_png(champion_figure(roc_points(champion.oof["y_true"].to_numpy(),
                                            champion.oof["p_stable"].to_numpy()),
                                 point, times, pyfunc_times, champion.name),
                 serving_dir / "champion.png")
        registry = {"name": version.name, "version": int(version.version),
                    "alias": alias, "new_version": existing is None,
                    "model_uri": model_uri(version.name, alias=alias) if alias
                    else model_uri(version.name, version=version.version),
                    "source": version.source, "artifact_digest": digest}
        write_json(registry, serving_dir / "registry.json")
        mlflow.log_params({"family": champion.family, "candidate": champion.name,
                           "artifact_digest": digest})
        log_metrics({**point, "latency": profile,  # roc_auc etc. as in the train runs
                     **({} if falls is None else {"fall_rule": {
                         "tolerance_q3_rad": falls.tolerance,
                         "tolerance_com_y_m": falls.com_height_tolerance}})})
        for path in (layout.champion_record, serving_dir / "latency.json",
                     champion_dir / MANIFEST_FILE):
            mlflow.log_artifact(str(path))
    print(f"champion {champion.name} ({', '.join(champion.features)}): OOF ROC AUC "
          f"{point['roc_auc']:.4f}, threshold {point['threshold']:.3g} (specificity "
          f"{point['specificity']:.3f}, recall {point['recall']:.3f}); single-step p50 "
          f"{profile['p50_ms']:.3f} ms, p99 {profile['p99_ms']:.3f} ms (pyfunc p99 "
          f"{profile['pyfunc_p99_ms']:.3f} ms); registry "
          f"{registry['model_uri']} = version {registry['version']}"
          + ("" if registry["new_version"] else " (unchanged artifact, no new version)"))


if __name__ == "__main__":
    main()
