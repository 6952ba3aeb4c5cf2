"""Time the PSV engine on a uniform sample of the pool of ``params.yaml``.

    python benchmarks/psv_speed.py --n 50 --seed 0 [--cold-too] --json PATH

Labels ``n`` conditions drawn uniformly from the pool (grid, filters and step limits of
``params.yaml``) sequentially in this process (one core) with the ``psv`` settings: the whole
certificate search of each condition, re-simulation included. ``mean_iterations`` counts every
IPOPT iteration of every attempt; ``worst_resim_error_rad`` is the largest re-simulation error
of a stable outcome's certificate. When ``psv.warm_start_library`` is set, the search starts
from the library file ``--library`` (the library stage's ``data/psv_library.parquet``);
``--cold-too`` also labels every condition with the cold search (no library), right after its
warm label in the same process, and reports both side by side (``cold``) with how many labels
agree. ``--versus KEY=VALUE ...`` does the same with a second search, the ``psv`` settings
with these values (YAML, e.g. ``warm_start_max_iter=null``; same
library file), reported as ``versus``: the side-by-side measure of a change to the search.
The JSON holds the summary of the default
search at its top level and that of each other arm under ``cold`` and ``versus``, each with
its ``labels_agree`` and ``label_changes`` against the default search and its
``per_condition`` outcomes (files written before 2026-12-23 night keep ``labels_agree`` at
the top level and have no ``per_condition``). ``--versus`` with ``--cold-too`` needs 10
problems, more than ``cached_problem`` keeps (8), so every condition rebuilds them: run
them separately.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from collections import Counter
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import yaml  # noqa: E402
from tqdm import tqdm  # noqa: E402

from step_viability.config import load_params  # noqa: E402
from step_viability.dataset.labelling import library_for  # noqa: E402
from step_viability.dataset.pool import build_pool, pool_states  # noqa: E402
from step_viability.psv.backend import cached_problem  # noqa: E402
from step_viability.psv.library import library_digest  # noqa: E402
from step_viability.psv.outcome import PSVOutcome  # noqa: E402
from step_viability.psv.params import cold_search  # noqa: E402
from step_viability.psv.search import label_state, refined_settings  # noqa: E402
from step_viability.robot.model import build_model  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--params", type=Path, default=Path("params.yaml"))
    parser.add_argument("--library", type=Path, default=None,
                        help="the warm-start library (default: the library stage's output)")
    parser.add_argument("--cold-too", action="store_true",
                        help="also label each condition without the warm-start library")
    parser.add_argument("--versus", nargs="+", default=None, metavar="KEY=VALUE",
                        help="also label each condition with these psv settings changed")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()

    params = load_params(args.params)
    args.library = args.library or params.layout(Path(".")).plan_library
    library = library_for(params.psv, args.library)
    arms = {}
    if args.versus:
        changes = {}
        for pair in args.versus:
            key, sep, value = pair.partition("=")
            if not sep:
                parser.error(f"--versus takes KEY=VALUE pairs, got {pair!r}")
            changes[key] = yaml.safe_load(value)
        versus = params.psv.model_validate(params.psv.model_dump() | changes)
        arms["versus"] = (versus, library_for(versus, args.library))
    if args.cold_too:
        arms["cold"] = (cold_search(params.psv), None)
    pool, _ = build_pool(params.dataset.grid, params.dataset.filters, params.psv, build_model())
    rng = np.random.default_rng(args.seed)
    conditions = pool_states(pool.take(np.sort(rng.choice(len(pool), size=args.n,
                                                          replace=False))))
    build_start = time.perf_counter()
    for settings in (params.psv, *refined_settings(params.psv)):
        cached_problem(settings)
    build_s = time.perf_counter() - build_start

    outcomes, others = [], {name: [] for name in arms}
    for s1 in tqdm(conditions, desc="PSV", unit="cond"):
        outcomes.append(label_state(params.psv, s1, library=library))
        for name, (settings, arm_library) in arms.items():
            others[name].append(label_state(settings, s1, library=arm_library))
    result = {"n": args.n, "seed": args.seed,
              "pool_size": int(len(pool)), "build_s": build_s,
              **summary(outcomes),
              "library_digest": None if library is None else library_digest(library),
              "psv": params.psv.model_dump(mode="json")}
    for name, arm in others.items():
        result[name] = summary(arm) | {
            "labels_agree": sum(a.status == b.status for a, b in zip(outcomes, arm,
                                                                     strict=True)),
            "label_changes": dict(Counter(f"{b.status}->{a.status}" for a, b in
                                          zip(outcomes, arm, strict=True)
                                          if a.status != b.status))}
    if args.versus:
        result["versus"]["psv_changes"] = dict(changes)
    result["load_average_1min"] = os.getloadavg()[0]
    print(f"{'conditions':>22}: {args.n} from a pool of {len(pool)}")
    for key in ("mean_iterations", "mean_s", "median_s", "p95_s", "max_s",
                "worst_resim_error_rad"):
        beside = "".join(f"   ({name}: {result[name][key]:.4f})" for name in others)
        print(f"{key:>22}: {result[key]:.4f}{beside}")
    print(f"{'labels':>22}: {result['label_counts']}")
    print(f"{'solver status':>22}: {result['status_counts']}")
    for name in others:
        print(f"{'labels agree, ' + name:>22}: {result[name]['labels_agree']} of {args.n} "
              f"{result[name]['label_changes']}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2) + "\n")


def summary(outcomes: list[PSVOutcome]) -> dict[str, Any]:
    """Time, iterations, attempts and outcomes of one search over the conditions."""
    resim = [o.plan.resimulation_error for o in outcomes if o.status == "stable"]
    times = np.array([o.wall_time_s for o in outcomes])
    return {
        "mean_s": float(times.mean()),
        "median_s": float(np.median(times)),
        "p95_s": float(np.percentile(times, 95)),
        "max_s": float(times.max()),
        "mean_iterations": float(np.mean([o.iterations for o in outcomes])),
        "mean_attempts": float(np.mean([o.attempts for o in outcomes])),
        "certificate_attempt_counts": dict(Counter(str(o.certificate_attempt)
                                                   for o in outcomes if o.status == "stable")),
        "status_counts": dict(Counter(o.solver_status for o in outcomes)),
        "label_counts": dict(Counter(o.status for o in outcomes)),
        "failed_fraction": sum(o.status == "failed" for o in outcomes) / len(outcomes),
        "worst_resim_error_rad": float(max(resim)) if resim else float("nan"),
        "per_condition": [{"status": o.status, "iterations": o.iterations,
                           "attempts": o.attempts} for o in outcomes],
    }


if __name__ == "__main__":
    main()
