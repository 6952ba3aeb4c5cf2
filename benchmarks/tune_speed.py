"""Time one tune@<family> (nested-CV Optuna, the default forest's cross-validation and the
gain's bootstrap) at the paper's size with the parameters of params.yaml and a profile's
``tuning_trials``, on the synthetic statistical-like family of ``train_speed.py``.

The paper profile has three families of 28 columns each, so three times ``tune_s`` is the
time of all its tune stages (target: 20 min, 1,200 s, for the three).

    python benchmarks/tune_speed.py --rows 8000 --profile paper \
        --json reports/benchmarks/tune_speed.json
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

import optuna  # noqa: E402

from step_viability.config import load_params  # noqa: E402
from step_viability.modeling.tuning import tune  # noqa: E402
from train_speed import synthetic_family  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", type=int, default=8000)
    parser.add_argument("--profile", default="paper", help="whose tuning_trials to use")
    parser.add_argument("--family", default="statistical", help="names the TPE seed")
    parser.add_argument("--n-jobs", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0, help="seed of the synthetic data")
    parser.add_argument("--json", type=Path, help="write the timings here")
    args = parser.parse_args()

    params = load_params(REPO / "params.yaml")
    params = params.model_copy(update={"profile": args.profile,
                                       "reports": params.profiles[args.profile].reports})
    modeling = params.modeling
    optuna.logging.set_verbosity(optuna.logging.WARNING)
    X, y = synthetic_family(args.rows, args.seed)
    durations: list[float] = []

    load_before, cpu_before = os.getloadavg()[0], time.process_time()
    start = time.perf_counter()
    result = tune(X, y, modeling, args.n_jobs, family=args.family,
                  on_trial=lambda trial: durations.append(trial["duration_s"]))
    seconds = time.perf_counter() - start
    gain = result.gain["roc_auc"]
    settings = modeling.tuning
    record = {
        "rows": args.rows, "features": X.shape[1], "n_jobs": args.n_jobs,
        "cpu_count": os.cpu_count(), "profile": args.profile,
        "n_trials": settings.n_trials, "n_startup_trials": settings.n_startup_trials,
        "search_trees": settings.search_trees, "pruning": settings.pruning,
        # other processes share the cores: the 1-minute load average before and after
        "load_average": [round(load_before, 2), round(os.getloadavg()[0], 2)],
        "tune_s": round(seconds, 1),
        # the work itself: on a machine of its own, wall ≈ cpu_s / cores_busy there
        "cpu_s": round(time.process_time() - cpu_before, 1),
        "three_families_s": round(3 * seconds, 1),
        "cores_busy": round((time.process_time() - cpu_before) / seconds, 2),
        "trials": len(result.trials),
        "pruned": int(result.trials["pruned"].sum()),
        "trial_s_median": round(sorted(durations)[len(durations) // 2], 3),
        "nested_roc_auc": round(result.evaluation.metrics["roc_auc"], 4),
        "roc_auc_gain": round(gain["gain"], 4),
        "roc_auc_gain_ci95": [round(v, 4) for v in gain["gain_ci95"]],
        "best_params": result.best_params,
    }
    print(json.dumps(record, indent=2))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(record, indent=2) + "\n")


if __name__ == "__main__":
    main()
