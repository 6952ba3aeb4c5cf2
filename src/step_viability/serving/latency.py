"""Latency profile of a classifier, from raw series to P(stable), measured in process.

Single step: the wall time of ``classifier.predict_step(series)`` (validation, the domain
check, the champion's features, the forest) for ``calls`` steps drawn with replacement from
the given steps; p50/p95/p99/max in milliseconds (``time.perf_counter_ns``). Batch: steps per second
of ``predict_proba`` on batches of ``batch`` validated steps. The scikit-learn reference path
computes the same features and calls ``RandomForestClassifier.predict_proba`` instead; the
pyfunc path calls the loaded MLflow model on a one-row DataFrame (MLflow's wrapper, the
table conversion and the output table included). Paired sets (held-out against grid steps,
say): alternating rounds in one process, so that a change in the machine's load falls on
every set alike.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
import pandas as pd
from sklearn.ensemble import RandomForestClassifier

from step_viability.serving.classifier import StepClassifier

RawStep = Mapping[str, Any]


def timings_ms(predict: Callable[[Any], object], steps: Sequence[Any], calls: int,
               seed: int, warm_up: int = 20) -> np.ndarray:
    """Wall time [ms] of ``predict`` on ``calls`` steps drawn (seeded) from ``steps``."""
    order = np.random.default_rng(seed).integers(0, len(steps), calls)
    for i in order[:warm_up]:
        predict(steps[i])
    out = np.empty(calls)
    for j, i in enumerate(order):
        start = time.perf_counter_ns()
        predict(steps[i])
        out[j] = (time.perf_counter_ns() - start) / 1e6
    return out


def quantiles_ms(times: np.ndarray, prefix: str = "") -> dict[str, float]:
    """``p50_ms``, ``p95_ms``, ``p99_ms``, ``max_ms``, ``mean_ms`` of ``times`` [ms]."""
    p50, p95, p99 = np.percentile(times, [50, 95, 99])
    return {f"{prefix}p50_ms": float(p50), f"{prefix}p95_ms": float(p95),
            f"{prefix}p99_ms": float(p99), f"{prefix}max_ms": float(times.max()),
            f"{prefix}mean_ms": float(times.mean())}


def sklearn_step_predictor(classifier: StepClassifier,
                           forest: RandomForestClassifier) -> Callable[[RawStep], float]:
    """The reference path: the classifier's validation and features, scikit-learn's forest."""
    def predict(series: RawStep) -> float:
        step = classifier.validated([series])[0]
        return float(forest.predict_proba(classifier.features(step)[np.newaxis])[0, 1])

    return predict


def batch_throughput(classifier: StepClassifier, steps: Sequence[RawStep], batch: int,
                     seed: int, repeats: int = 5) -> float:
    """Best of ``repeats`` steps-per-second of validating and predicting ``batch`` steps."""
    order = np.random.default_rng(seed).integers(0, len(steps), batch)
    rows = [steps[i] for i in order]
    best = np.inf
    for _ in range(repeats):
        start = time.perf_counter()
        classifier.predict_proba(classifier.validated(rows))
        best = min(best, time.perf_counter() - start)
    return batch / best


def latency_profile(classifier: StepClassifier, steps: Sequence[RawStep], times_ms: np.ndarray,
                    batch: int, seed: int) -> dict[str, float]:
    """The quantiles of single-step ``times_ms`` (from :func:`timings_ms` on ``steps``) and
    the batch throughput of the fast path (module docstring)."""
    return {**quantiles_ms(times_ms), "calls": int(times_ms.size),
            "n_distinct_steps": len(steps), "batch_size": batch,
            "batch_steps_per_s": batch_throughput(classifier, steps, batch, seed)}


def pyfunc_timings_ms(model: Any, steps: Sequence[RawStep], calls: int,
                      seed: int) -> np.ndarray:
    """Wall time [ms] of a loaded pyfunc's ``predict`` on one-row DataFrames of ``calls``
    steps drawn (seeded) from ``steps``: what a caller of the served model in process pays."""
    frames = [pd.DataFrame([dict(step)]) for step in steps]
    return timings_ms(lambda i: model.predict(frames[i]), range(len(frames)), calls, seed)


def paired_latency(predict: Callable[[Any], object],
                   sets: Mapping[str, Sequence[Any]], calls: int, seed: int,
                   rounds: int = 4) -> dict[str, dict[str, float]]:
    """Single-step wall times [ms] of ``predict`` on each named set of steps, measured in
    ``rounds`` alternating rounds of ``calls // rounds`` calls per set (each round seeded
    from ``seed``); the quantiles of ``latency.quantiles_ms`` per set."""
    times: dict[str, list[np.ndarray]] = {name: [] for name in sets}
    per_round = max(1, calls // rounds)
    for r in range(rounds):
        for s, (name, steps) in enumerate(sets.items()):
            times[name].append(timings_ms(predict, steps, per_round, seed + 1000 * r + s))
    return {name: {**quantiles_ms(np.concatenate(parts)), "calls": per_round * rounds,
                   "n_distinct_steps": len(sets[name])}
            for name, parts in times.items()}
