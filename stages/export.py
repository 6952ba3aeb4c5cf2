"""Stage export: the champion as C for the robot, compiled and checked against Python.

    python stages/export.py

Reads models/champion; writes models/embedded/ (step_viability.h, step_viability.c,
harness.c, Makefile: the champion's features and forest, docs/serving.md) and
reports/serving/embedded.json (the check and the timing; measured, so not cached). The
check compiles the sources with gcc in a temporary directory and runs the harness on every
balanced step of data/steps.parquet: the labels, the domain decisions (in the domain or not,
and the first bound broken) and the visible falls (the bound crossed, serving.falls) must
equal the served classifier's answers and the probabilities
agree to 1e-6, or the stage fails. MLflow: run ``export`` with the agreement
and the time per step as metrics and the sources as artifacts.
"""

from __future__ import annotations

import shutil
import tempfile
from collections.abc import Sequence
from pathlib import Path

import mlflow

from step_viability.config import load_stage_params
from step_viability.serving.artifact import load_classifier
from step_viability.serving.c_export.harness import (
    agreement,
    compile_harness,
    harness_answers,
    time_harness,
)
from step_viability.serving.c_export.sources import write_c_sources
from step_viability.serving.champion import raw_steps
from step_viability.tracking.runs import log_metrics, stage_run
from step_viability.workspace import stage_parser, write_json

TOLERANCE = 1e-6


def main(argv: Sequence[str] | None = None) -> None:
    parser = stage_parser(__doc__, n_jobs_help=None)
    parser.add_argument("--cc", default="gcc", help="C compiler of the check")
    args = parser.parse_args(argv)
    params = load_stage_params(args.params)
    layout = params.layout(args.root)
    out_dir = layout.embedded_dir

    with stage_run("export", params={"cc": args.cc},
                   record_path=layout.run_record("export")):
        classifier = load_classifier(layout.champion_dir)
        if out_dir.exists():
            shutil.rmtree(out_dir)
        sources = write_c_sources(classifier, out_dir)
        steps = classifier.validated(raw_steps(layout.steps, params.features.series))
        expected = classifier.answer(steps)
        with tempfile.TemporaryDirectory() as build:
            for path in sources:
                shutil.copy(path, build)
            executable = compile_harness(Path(build), args.cc)
            c = harness_answers(executable, steps)
            us_per_step = time_harness(executable, steps)
        compared = agreement(c, expected)
        same_labels, same_domain = compared["labels_equal"], compared["domain_equal"]
        same_falls = compared["falls_equal"]
        largest, n_outside = compared["max_abs_diff"], compared["n_out_of_domain"]
        check = {"n_steps": len(steps), "labels_equal": same_labels,
                 "domain_equal": same_domain, "n_out_of_domain": n_outside,
                 "falls_equal": same_falls, "n_visible_falls": compared["n_visible_falls"],
                 "max_abs_diff": largest, "tolerance": TOLERANCE,
                 "c_us_per_step": us_per_step, "compiler": args.cc,
                 "files": sorted(p.name for p in sources)}
        write_json(check, layout.serving_dir / "embedded.json")
        log_metrics({"max_abs_diff": largest, "labels_equal": float(same_labels),
                     "domain_equal": float(same_domain), "n_out_of_domain": n_outside,
                     "falls_equal": float(same_falls),
                     "n_visible_falls": compared["n_visible_falls"],
                     "c_us_per_step": us_per_step})
        mlflow.log_artifacts(str(out_dir), "embedded")
        if not same_labels or not same_domain or not same_falls or largest > TOLERANCE:
            raise SystemExit(f"error: the C export disagrees with Python: labels equal "
                             f"{same_labels}, domain decisions equal {same_domain}, visible "
                             f"falls equal {same_falls}, max |Δp| {largest:.3g} (tolerance "
                             f"{TOLERANCE})")
    print(f"exported {len(classifier.columns)} features and {classifier.forest.n_trees} trees "
          f"to {out_dir}: {len(steps)} steps ({n_outside} out of the domain, "
          f"{compared['n_visible_falls']} visibly falling), labels, domain decisions and "
          f"visible falls equal, max |Δp| {largest:.3g}, {us_per_step:.2f} µs per step")


if __name__ == "__main__":
    main()
