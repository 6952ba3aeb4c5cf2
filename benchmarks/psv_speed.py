"""Time the PSV engine on conditions drawn from the section 2.3 grid (after the filters).

    python benchmarks/psv_speed.py --n 50 --seed 0 --json PATH

Labels ``n`` conditions sequentially in this process (one core), then re-simulates step 1
of every stable plan with the planned torques and reports the worst joint-angle error.
"""

from __future__ import annotations

import argparse
import json
import os
import time
from collections import Counter
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

from step_viability.dataset.filters import FilterSpec, filter_masks  # noqa: E402
from step_viability.dataset.grid import GridSpec, initial_conditions  # noqa: E402
from step_viability.psv.problem import build_problem  # noqa: E402
from step_viability.psv.settings import PSVSettings  # noqa: E402
from step_viability.psv.solve import solve_psv  # noqa: E402
from step_viability.psv.trajectory import resimulate_step  # noqa: E402
from step_viability.robot import build_model  # noqa: E402


def filtered_pool(grid: GridSpec, filters: FilterSpec) -> np.ndarray:
    """Grid states that pass all three filters."""
    model = build_model()
    states = initial_conditions(grid, model)
    keep = np.logical_and.reduce(list(filter_masks(model, states, filters).values()))
    return states[keep]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=50)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()

    pool = filtered_pool(GridSpec(), FilterSpec())
    rng = np.random.default_rng(args.seed)
    conditions = pool[np.sort(rng.choice(len(pool), size=args.n, replace=False))]
    build_start = time.perf_counter()
    problem = build_problem(PSVSettings())
    build_s = time.perf_counter() - build_start

    outcomes = [solve_psv(problem, s1) for s1 in tqdm(conditions, desc="PSV", unit="cond")]
    resim = [resimulate_step(problem.model, o.solution)
             for o in tqdm(outcomes, desc="re-simulation") if o.status == "stable"]
    times = np.array([o.wall_time_s for o in outcomes])
    result = {
        "n": args.n,
        "seed": args.seed,
        "pool_size": int(len(pool)),
        "build_s": build_s,
        "median_s": float(np.median(times)),
        "p95_s": float(np.percentile(times, 95)),
        "max_s": float(times.max()),
        "mean_iterations": float(np.mean([o.iterations for o in outcomes])),
        "status_counts": dict(Counter(o.solver_status for o in outcomes)),
        "label_counts": dict(Counter(o.status for o in outcomes)),
        "failed_fraction": sum(o.status == "failed" for o in outcomes) / args.n,
        "worst_resim_error_rad": float(max(resim)) if resim else float("nan"),
        "load_average_1min": os.getloadavg()[0],
    }
    print(f"{'conditions':>22}: {args.n} from a pool of {len(pool)}")
    for key in ("median_s", "p95_s", "max_s", "worst_resim_error_rad"):
        print(f"{key:>22}: {result[key]:.4f}")
    print(f"{'labels':>22}: {result['label_counts']}")
    print(f"{'solver status':>22}: {result['status_counts']}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
