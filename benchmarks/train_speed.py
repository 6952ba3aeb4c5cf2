"""Time train (5-fold CV + the final forest) + importance (all four methods) + ablation
(top-k per method and PCA-k) for one feature family at the paper's size, with the default
modeling parameters.

The family is synthetic but shaped like the statistical one: 4 series (Q3, CoM_y, PSW_x, PSW_y)
of 150–800 samples per step, 7 statistics each (28 columns, strongly correlated like real
mean/min/max/q10), and a label that is a nonlinear function of the trunk's lean and the swing
foot's placement plus noise, so the forest reaches a paper-like ROC AUC of about 0.9.

    python benchmarks/train_speed.py --rows 8000 --json reports/benchmarks/train_speed.json
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import time
from pathlib import Path

import numpy as np
import pandas as pd
from joblib.externals.loky import get_reusable_executor

from step_viability.modeling.ablation import ablate
from step_viability.modeling.cross_validation import assign_folds, cross_validate
from step_viability.modeling.estimators import make_forest
from step_viability.modeling.importance import by_series, compute_importances
from step_viability.modeling.metrics import evaluate
from step_viability.modeling.params import IMPORTANCE_METHODS, ModelingParams

SERIES = ("Q3", "CoM_y", "PSW_x", "PSW_y")
STATISTICS = ("mean", "variance", "skewness", "kurtosis", "minimum", "maximum", "quantile_10")


def _statistics(x: np.ndarray) -> list[float]:
    centred = x - x.mean()
    variance = np.mean(centred**2)
    return [
        float(x.mean()),
        float(variance),
        float(np.mean(centred**3) / variance**1.5),
        float(np.mean(centred**4) / variance**2),
        float(x.min()),
        float(x.max()),
        float(np.quantile(x, 0.1)),
    ]


def _cpu_seconds() -> float:
    own, children = (
        resource.getrusage(who) for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN)
    )
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def _own_cpu_seconds() -> float:
    own = resource.getrusage(resource.RUSAGE_SELF)
    return own.ru_utime + own.ru_stime


def synthetic_family(rows: int, seed: int) -> tuple[pd.DataFrame, np.ndarray]:
    """A statistical-like feature table (index ``step_id``) and stable = 1 labels."""
    rng = np.random.default_rng(seed)
    lean_rate = rng.normal(size=rows)  # trunk falling forward (> 0) or backward
    trunk_start = rng.normal(0.0, 0.1, size=rows)
    placement = rng.normal(size=rows)  # swing foot landing long (> 0) or short
    clearance = rng.uniform(0.01, 0.05, size=rows)
    com_height = rng.normal(0.55, 0.01, size=rows)
    durations = rng.integers(150, 801, size=rows)

    table = []
    for i in range(rows):
        phase = np.linspace(0.0, 1.0, durations[i])
        noise = rng.normal(0.0, 0.003, size=(4, phase.size))
        stride = 0.12 * (1 + 0.1 * durations[i] / 800)
        series = (
            trunk_start[i] + 0.15 * lean_rate[i] * phase**2 + 0.02 * np.sin(2 * np.pi * phase),
            com_height[i] - 0.01 * (1 + 0.3 * lean_rate[i]) * (1 - (2 * phase - 1) ** 2),
            -stride + (2 * stride + 0.03 * placement[i]) * (3 * phase**2 - 2 * phase**3),
            clearance[i] * np.sin(np.pi * phase) ** (1 + 0.5 * abs(placement[i])),
        )
        table.append([v for s, e in zip(series, noise, strict=True) for v in _statistics(s + e)])

    danger = (1.2 * lean_rate + 3 * trunk_start) ** 2 + 0.5 * (placement - 0.5 * lean_rate) ** 2
    danger += rng.normal(0.0, 0.7, size=rows)
    labels = (danger < np.median(danger)).astype(int)
    columns = [f"{s}__{f}" for s in SERIES for f in STATISTICS]
    index = pd.RangeIndex(rows, name="step_id")
    return pd.DataFrame(table, columns=columns, index=index), labels


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rows", type=int, default=8000)
    parser.add_argument("--n-jobs", type=int, default=2)
    parser.add_argument("--seed", type=int, default=0, help="seed of the synthetic data")
    parser.add_argument("--json", type=Path, help="write the timings here")
    args = parser.parse_args()

    params = ModelingParams()
    X, y = synthetic_family(args.rows, args.seed)

    load_before, cpu_before = os.getloadavg()[0], _cpu_seconds()
    start = time.perf_counter()
    folds = assign_folds(y, params.cv)
    cv_result = cross_validate(X, y, make_forest(params.model, args.n_jobs), folds)
    evaluation = evaluate(cv_result.oof, params.metrics.threshold)
    make_forest(params.model, args.n_jobs).fit(X, y)  # the model a train stage would log
    trained = time.perf_counter()
    by_method, tables = {}, []
    for method in IMPORTANCE_METHODS:  # one at a time, to see which of them use both cores
        wall, cpu = time.perf_counter(), _own_cpu_seconds()
        tables.append(compute_importances(X, y, cv_result, params, args.n_jobs, [method]).table)
        seconds = time.perf_counter() - wall
        by_method[method] = {"s": round(seconds, 2),
                             "cores_busy": round((_own_cpu_seconds() - cpu) / seconds, 2)}
    ranked = time.perf_counter()
    ablation = ablate(X, y, params, args.n_jobs)
    done = time.perf_counter()
    get_reusable_executor().shutdown(wait=True)  # reap joblib's workers to count their CPU time

    result = {
        "rows": args.rows,
        "features": X.shape[1],
        "n_jobs": args.n_jobs,
        "cpu_count": os.cpu_count(),
        # other processes share the cores: the 1-minute load average before and after
        "load_average": [round(load_before, 2), round(os.getloadavg()[0], 2)],
        "train_s": round(trained - start, 2),
        "importance_s": round(ranked - trained, 2),
        # CPU seconds of this process (the forests' threads) per second of wall time
        "importance_by_method": by_method,
        "ablate_s": round(done - ranked, 2),
        "total_s": round(done - start, 2),
        # CPU seconds of this process and its worker processes, data generation excluded:
        # less sensitive to other work on the machine than the wall-clock times
        "cpu_s": round(_cpu_seconds() - cpu_before, 1),
        "roc_auc": {
            "all_features": round(evaluation.metrics["roc_auc"], 4),
            **{arm: round(v, 4) for arm, v in ablation.metrics["roc_auc"].items()},
        },
        "top_series": by_series(pd.concat(tables)).groupby("method")["series"].first().to_dict(),
    }
    print(f"{'phase':<12}{'seconds':>10}")
    for phase in ("train_s", "importance_s", "ablate_s", "total_s", "cpu_s"):
        print(f"{phase:<12}{result[phase]:>10.1f}")
    for method, figures in by_method.items():
        print(f"  {method:<12}{figures['s']:>8.1f} s on {figures['cores_busy']:.2f} cores")
    print("load average before/after:", result["load_average"])
    print("ROC AUC:", result["roc_auc"])
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
