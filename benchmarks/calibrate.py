"""Calibrate the unpublished step limits against the paper's pool size and stable fraction.

    python benchmarks/calibrate.py --n 400 --seed 0 --json reports/calibration/calibration.json

Two sweeps (docs/calibration.md):

* **pool size** — for every minimum step time of ``POOL_STEP_TIMES`` (the one parameter
  ``psv.step_duration[0]``, also Δt_min of the capturability filter) and every grid
  ``max_speed`` of ``POOL_MAX_SPEEDS``: the number of grid states that pass the filters
  (cheap: no solve), against the paper's 74,618;
* **labels** — for each candidate of ``CANDIDATES`` (overrides of ``params.yaml``'s ``psv``
  and ``dataset.grid``): ``n`` conditions drawn uniformly from its pool and labelled with
  the full certificate search (``label_state``, ``--workers`` processes), giving the stable
  fraction of the decided labels with its exact 95% interval, the failed fraction, the median
  and mean solve time and the mean IPOPT iterations.

Per-condition rows are appended to ``<records>/<candidate>.jsonl`` as they finish, so an
interrupted sweep resumes where it stopped (delete a candidate's file when its definition or
the search changes: the rows are keyed by condition id only).
"""

from __future__ import annotations

import argparse
import json
import os
from collections import Counter
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

from step_viability.config import load_params  # noqa: E402
from step_viability.dataset.filters import com_states, filter_masks  # noqa: E402
from step_viability.dataset.grid import GridParams, initial_conditions  # noqa: E402
from step_viability.dataset.label_run import PAPER_STABLE_FRACTION  # noqa: E402
from step_viability.dataset.pool import PAPER_POOL_SIZE, build_pool, pool_states  # noqa: E402
from step_viability.psv.params import PSVParams  # noqa: E402
from step_viability.robot.model import build_model  # noqa: E402
from step_viability.stats import clopper_pearson  # noqa: E402

POOL_STEP_TIMES = (0.15, 0.175, 0.2, 0.225, 0.25)
POOL_MAX_SPEEDS = (12.0, 15.0, 18.0, 21.0)
TRUNK_45 = (-0.7853982, 0.7853982)
# what every candidate shares unless it says otherwise: the trunk range and the four
# starts the sweep ran with (the other psv settings are params.yaml's)
SWEEP_BASE: dict[str, Any] = {"trunk_range": (-1.5707963, 0.7853982),
                              "initial_guess_fractions": (0.5, 0.0, 1.0, 0.25)}
CANDIDATES: dict[str, dict[str, Any]] = {
    "issue-0.15s-15rad": {"psv": {"step_duration": (0.15, 0.45)}, "max_speed": 15.0},
    "0.175s-18rad": {"psv": {"step_duration": (0.175, 0.45)}, "max_speed": 18.0},
    "0.175s-18rad-trunk45": {"psv": {"step_duration": (0.175, 0.45), "trunk_range": TRUNK_45},
                             "max_speed": 18.0},
    "0.2s-21rad": {"psv": {"step_duration": (0.2, 0.45), "max_angular_velocity": 21.0},
                   "max_speed": 21.0},
    "issue-0.15s-15rad-trunk45": {"psv": {"step_duration": (0.15, 0.45),
                                          "trunk_range": TRUNK_45}, "max_speed": 15.0},
    "0.175s-18rad-trunk45-clear1cm": {"psv": {"step_duration": (0.175, 0.45),
                                              "trunk_range": TRUNK_45,
                                              "swing_clearance": 0.01}, "max_speed": 18.0},
}


def pool_sizes(base: PSVParams) -> list[dict[str, Any]]:
    """Pool size for every (minimum step time, max_speed) of the pool sweep."""
    model = build_model()
    filters = load_params().dataset.filters
    rows = []
    for max_speed in POOL_MAX_SPEEDS:
        states = initial_conditions(GridParams(max_speed=max_speed), model)
        com = com_states(model, states)
        for step_time in POOL_STEP_TIMES:
            limits = base.model_copy(update={"step_duration": (step_time, base.step_duration[1])})
            masks = filter_masks(model, states, filters, limits, com=com)
            size = int(np.logical_and.reduce(list(masks.values())).sum())
            rows.append({"min_step_time": step_time, "max_speed": max_speed,
                         "n_grid_states": int(len(states)), "pool_size": size,
                         "pool_over_paper": size / PAPER_POOL_SIZE})
        del states, com
    return rows


def _label(condition_id: int, s1: np.ndarray, settings_json: str) -> dict[str, Any]:
    from step_viability.psv.search import label_state

    outcome = label_state(PSVParams.model_validate_json(settings_json), s1)
    return {"condition_id": condition_id, "status": outcome.status, "reason": outcome.reason,
            "iterations": outcome.iterations, "attempts": outcome.attempts,
            "wall_time_s": outcome.wall_time_s}


def label_candidate(name: str, overrides: dict[str, Any], n: int, seed: int, workers: int,
                    records: Path) -> dict[str, Any]:
    """The label sweep of one candidate (module docstring)."""
    params = load_params()
    settings = params.psv.model_copy(update=SWEEP_BASE | overrides["psv"])
    grid = params.dataset.grid.model_copy(update={"max_speed": overrides["max_speed"]})
    pool, _ = build_pool(grid, params.dataset.filters, settings, build_model())
    rows = np.sort(np.random.default_rng(seed).choice(len(pool), size=n, replace=False))
    ids = pool["condition_id"].to_numpy()[rows]
    states = pool_states(pool.take(rows))
    path = records / f"{name}.jsonl"
    done = {}
    if path.is_file():
        done = {r["condition_id"]: r for r in map(json.loads, path.read_text().splitlines())}
    todo = [(int(i), s) for i, s in zip(ids, states, strict=True) if int(i) not in done]
    with ProcessPoolExecutor(workers) as executor:
        futures = [executor.submit(_label, i, s, settings.model_dump_json()) for i, s in todo]
        for future in tqdm(as_completed(futures), total=len(futures), desc=name, unit="cond"):
            record = future.result()
            done[record["condition_id"]] = record
            with path.open("a") as handle:
                handle.write(json.dumps(record) + "\n")
    results = [done[int(i)] for i in ids]
    status = Counter(r["status"] for r in results)
    decided = status["stable"] + status["unstable"]
    times = np.array([r["wall_time_s"] for r in results])
    return {
        "name": name,
        "psv_overrides": SWEEP_BASE | overrides["psv"],
        "max_speed": overrides["max_speed"],
        "pool_size": int(len(pool)),
        "pool_over_paper": len(pool) / PAPER_POOL_SIZE,
        "n": n,
        "counts": dict(status),
        "stable_fraction": status["stable"] / decided if decided else None,
        "stable_fraction_ci95": clopper_pearson(status["stable"], decided),
        "failed_fraction": status["failed"] / n,
        "median_s": float(np.median(times)),
        "mean_s": float(times.mean()),
        "mean_iterations": float(np.mean([r["iterations"] for r in results])),
        "reasons": dict(Counter(r["reason"] for r in results)),
        "load_average_1min": os.getloadavg()[0],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=400)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--only", nargs="*", default=None, help="candidate names")
    parser.add_argument("--records", type=Path, default=Path("data/calibration"))
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()

    args.records.mkdir(parents=True, exist_ok=True)
    result: dict[str, Any] = {"paper_pool_size": PAPER_POOL_SIZE,
                              "paper_stable_fraction": PAPER_STABLE_FRACTION,
                              "seed": args.seed}
    result["pool_sweep"] = pool_sizes(load_params().psv)
    for row in result["pool_sweep"]:
        print(f"T_min {row['min_step_time']:.3f} s, max_speed {row['max_speed']:4.1f}: "
              f"pool {row['pool_size']:>7,} ({row['pool_over_paper']:.2f} x paper)")
    names = args.only if args.only is not None else list(CANDIDATES)
    result["candidates"] = [label_candidate(name, CANDIDATES[name], args.n, args.seed,
                                            args.workers, args.records) for name in names]
    for row in result["candidates"]:
        low, high = row["stable_fraction_ci95"]
        print(f"{row['name']:>28}: pool {row['pool_size']:>7,}, stable "
              f"{row['stable_fraction']:.3f} [{low:.3f}, {high:.3f}], failed "
              f"{row['failed_fraction']:.3f}, median {row['median_s']:.2f} s, "
              f"{row['mean_iterations']:.0f} iterations")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
