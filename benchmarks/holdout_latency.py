"""Latency of the served champion on held-out continuous steps against grid steps.

    python benchmarks/holdout_latency.py --calls 2000 --json PATH

The held-out steps are the decided rows of data/holdout.parquet (the holdout stage) that the
served visible-fall rule does not answer; the grid steps are the balanced steps of
data/steps.parquet. Both go through ``StepClassifier.predict_step`` of models/champion
(validation, domain, features, flat forest), one step per call, ``--calls`` calls per set in
``--rounds`` alternating rounds in one process (``serving.latency.paired_latency``: a change
in the machine's load falls on both sets). Printed, and written with ``--json``: per set
p50/p95/p99/max/mean [ms], the calls and the number of distinct steps, the ratio of the
held-out p50 and p99 to the grid's, and the load average at the start and the end (the
machine is shared: a figure means little without it).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
from pathlib import Path
from typing import Any

from step_viability.config import load_params
from step_viability.modeling.offgrid import HeldOutSet
from step_viability.serving.artifact import load_champion
from step_viability.serving.champion import raw_steps
from step_viability.serving.latency import paired_latency
from step_viability.serving.offgrid import served_answers

ROOT = Path(__file__).resolve().parents[1]


def measure(root: Path, params_path: Path, calls: int, rounds: int, seed: int) -> dict[str, Any]:
    """The figures of the module docstring for the workspace ``root``."""
    params = load_params(params_path)
    layout = params.layout(root)
    series = tuple(params.features.series)
    manifest, forest = load_champion(layout.champion_dir)
    classifier = manifest.classifier(forest)
    held_out = HeldOutSet.read(layout.holdout, series)
    steps = [held_out.step(i) for i in range(len(held_out))]
    answers = served_answers(classifier, steps)
    keep = (answers["visible_fall"] == "") & ~answers["undefined"]
    held = [step for step, k in zip(steps, keep, strict=True) if k]
    if not held:
        raise SystemExit("error: no held-out step to time (run dvc repro holdout)")
    load_start = os.getloadavg()
    sets = paired_latency(classifier.predict_step,
                          {"holdout": held, "grid": raw_steps(layout.steps, series)},
                          calls, seed, rounds)
    load_end = os.getloadavg()
    return {
        **sets,
        "holdout_over_grid": {q: sets["holdout"][f"{q}_ms"] / sets["grid"][f"{q}_ms"]
                              for q in ("p50", "p99")},
        "champion": manifest.candidate, "profile": params.profile,
        "rounds": rounds, "seed": seed,
        "load_average_1min": {"start": load_start[0], "end": load_end[0]},
        "cpu_count": os.cpu_count(), "machine": platform.machine(),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", type=Path, default=ROOT, help="the workspace")
    parser.add_argument("--params", type=Path, default=None, help="default: ROOT/params.yaml")
    parser.add_argument("--calls", type=int, default=2000, help="single-step calls per set")
    parser.add_argument("--rounds", type=int, default=4, help="alternating rounds")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path, default=None, help="write the figures here")
    args = parser.parse_args()
    result = measure(args.root, args.params or args.root / "params.yaml", args.calls,
                     args.rounds, args.seed)
    for name in ("holdout", "grid"):
        r = result[name]
        print(f"{name:8s} p50 {r['p50_ms']:.4f} ms  p99 {r['p99_ms']:.4f} ms  "
              f"({r['calls']} calls over {r['n_distinct_steps']} steps)")
    ratio = result["holdout_over_grid"]
    print(f"held-out / grid: p50 {ratio['p50']:.3f}, p99 {ratio['p99']:.3f}; load "
          f"{result['load_average_1min']['start']:.2f} → {result['load_average_1min']['end']:.2f}")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
