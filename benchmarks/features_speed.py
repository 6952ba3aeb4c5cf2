"""Feature extraction speed: this project against tsfresh 0.21.2 + nolds 0.6.2 (same features).

    python benchmarks/features_speed.py --steps 1000 --length 400 --json PATH

Times the paper's three families (84 features) of params.yaml on the same synthetic steps
(``n_steps`` x 4 series x ``length`` samples): ours in one call per family, the reference as
tsfresh's calculators and nolds' functions (fit="poly", the same windows and radii) called on
each series, which is what tsfresh + nolds offer for these features (tsfresh's
``extract_features`` has no mean-crossing count and adds its own overhead). Then the latency of
one step: all 84 features, and 5 selected ones. Single-threaded throughout.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
import warnings
from collections.abc import Callable
from pathlib import Path

import nolds
import numba
import numpy as np
from tsfresh.feature_extraction import feature_calculators as fc

from step_viability.config import load_params
from step_viability.features.extract import ExtractionPlan, FeatureTask, extract, plan_family
from step_viability.features.synthetic import synthetic_steps

FAMILIES = ("statistical", "temporal", "advanced")
TOP5 = (
    "Q3__mean",
    "Q3__minimum",
    "Q3__longest_run_above_mean",
    "PSW_x__mean_abs_change",
    "PSW_x__tra_lag5",
)


def reference_calculator(task: FeatureTask) -> Callable[[np.ndarray], float]:
    """The tsfresh or nolds call computing ``task``'s feature (its closest definition)."""
    p = task.feature.params
    tsfresh = {
        "mean": fc.mean,
        "variance": fc.variance,
        "skewness": fc.skewness,
        "kurtosis": fc.kurtosis,
        "minimum": fc.minimum,
        "maximum": fc.maximum,
        "quantile": lambda x: fc.quantile(x, p["q"]),
        "length": fc.length,
        "peaks": lambda x: fc.number_peaks(x, p["support"]),
        "mean_crossings": lambda x: fc.number_crossing_m(x, np.mean(x)),
        "longest_run_above_mean": fc.longest_strike_above_mean,
        "longest_run_below_mean": fc.longest_strike_below_mean,
        "mean_abs_change": fc.mean_abs_change,
        "autocorr_mean": lambda x: fc.agg_autocorrelation(
            x, [{"f_agg": "mean", "maxlag": p["max_lag"]}]
        )[0][1],
        "tra": lambda x: fc.time_reversal_asymmetry_statistic(x, p["lag"]),
        "c3": lambda x: fc.c3(x, p["lag"]),
    }
    if task.feature.name in tsfresh:
        return tsfresh[task.feature.name]

    def windows(x: np.ndarray) -> list[int]:
        w = p["windows"]
        return nolds.logarithmic_n(w.min, w.max_fraction * x.size, w.factor)

    def radii(x: np.ndarray) -> list[float]:
        r, sd = p["radii"], np.std(x, ddof=1)
        return nolds.logarithmic_r(r.min * sd, r.max * sd, r.factor)

    nolds_calls = {
        "corr_dim": lambda x: nolds.corr_dim(
            x, p["emb_dim"], lag=p["lag"], rvals=radii(x), fit="poly"
        ),
        "hurst_rs": lambda x: nolds.hurst_rs(
            x, nvals=windows(x), fit="poly", corrected=p["corrected"], unbiased=p["unbiased"]
        ),
        "dfa": lambda x: nolds.dfa(
            x,
            nvals=windows(x),
            overlap=p["overlap"],
            order=p["order"],
            fit_trend="poly",
            fit_exp="poly",
        ),
    }
    return nolds_calls[task.feature.name]


def timed(run: Callable[[], object]) -> tuple[float, float]:
    """Wall-clock and CPU seconds of ``run()``."""
    wall, cpu = time.perf_counter(), time.process_time()
    run()
    return time.perf_counter() - wall, time.process_time() - cpu


def time_reference(
    plans: list[ExtractionPlan], batch: np.ndarray
) -> dict[str, tuple[float, float]]:
    """Wall-clock and CPU seconds per family of the reference on every series of ``batch``."""

    def run(calculators: list[Callable[[np.ndarray], float]]) -> None:
        for x in batch.reshape(-1, batch.shape[2]):
            for calculate in calculators:
                calculate(x)

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return {
            family: timed(lambda p=plan: run([reference_calculator(t) for t in p.tasks]))
            for family, plan in zip(FAMILIES, plans, strict=True)
        }


def latency_ms(run: Callable[[], object], repeats: int) -> tuple[float, float]:
    """Median and minimum milliseconds of ``run()`` over ``repeats`` calls."""
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        run()
        times.append(time.perf_counter() - start)
    return statistics.median(times) * 1e3, min(times) * 1e3


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=1000)
    parser.add_argument("--length", type=int, default=400)
    parser.add_argument("--params", type=Path, default=Path("params.yaml"))
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--repeats", type=int, default=1000, help="single-step timings")
    parser.add_argument("--batch-repeats", type=int, default=3, help="timings of our batch")
    parser.add_argument(
        "--reference-steps",
        type=int,
        default=None,
        help="time the reference on the first K steps only and scale to all (default: all)",
    )
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()

    config = load_params(args.params).features
    plans = [plan_family(config, family) for family in FAMILIES]
    generated = synthetic_steps([args.length] * args.steps, seed=args.seed)
    series = plans[0].series  # the families share params.yaml's series, in this order
    batch = np.stack([np.stack(generated[name]) for name in series], axis=1)  # steps, series, N
    one_step = np.ascontiguousarray(batch[0])
    for plan in plans:  # compile (or load numba's cache) before timing
        extract(plan, batch[:2])

    # ours: the median of --batch-repeats runs (one run of ~1 s is at the mercy of other jobs)
    ours_runs = {
        family: [timed(lambda p=plan: extract(p, batch)) for _ in range(args.batch_repeats)]
        for family, plan in zip(FAMILIES, plans, strict=True)
    }
    ours_wall = {f: statistics.median(w for w, _ in runs) for f, runs in ours_runs.items()}
    ours_cpu = {f: statistics.median(c for _, c in runs) for f, runs in ours_runs.items()}

    reference_steps = args.reference_steps or args.steps
    scale = args.steps / reference_steps
    measured = time_reference(plans, batch[:reference_steps])
    reference_wall = {family: w * scale for family, (w, _) in measured.items()}
    reference_cpu = {family: c * scale for family, (_, c) in measured.items()}
    ours_s, reference_s = sum(ours_cpu.values()), sum(reference_cpu.values())
    ours_wall_s, reference_wall_s = sum(ours_wall.values()), sum(reference_wall.values())

    all_ms, all_min_ms = latency_ms(lambda: [extract(p, one_step) for p in plans], args.repeats)
    top5_plans = []
    for plan in plans:
        wanted = [c for c in TOP5 if c in plan.columns]
        if wanted:
            top5_plans.append(plan.select(wanted))
    top5_ms, top5_min_ms = latency_ms(
        lambda: [extract(p, one_step) for p in top5_plans], args.repeats
    )

    result = {
        "steps": args.steps,
        "length": args.length,
        "series": list(series),
        "features": sum(len(p.columns) for p in plans),
        "ours_s": ours_s,
        "reference_s": reference_s,
        "speedup": reference_s / ours_s,
        "ours_wall_s": ours_wall_s,
        "reference_wall_s": reference_wall_s,
        "speedup_wall": reference_wall_s / ours_wall_s,
        "single_step_all_ms": all_ms,
        "single_step_top5_ms": top5_ms,
        "single_step_all_min_ms": all_min_ms,
        "single_step_top5_min_ms": top5_min_ms,
        "ours_by_family_s": ours_cpu,
        "reference_by_family_s": reference_cpu,
        "reference_steps_timed": reference_steps,
        "top5_columns": list(TOP5),
        "single_step_repeats": args.repeats,
        "batch_repeats": args.batch_repeats,
        "timing": "single thread; *_s: CPU seconds (process_time), *_wall_s: wall clock, both "
        "for ours the median of batch_repeats runs, for the reference one pass; latencies: "
        "wall-clock medians",
        "machine": {"cpu": platform.processor() or platform.machine(), "numba": numba.__version__},
    }
    print(f"CPU seconds, {args.steps} steps x {len(series)} series x {args.length} samples")
    print(f"{'':16s}{'ours':>10s}{'tsfresh+nolds':>16s}{'speedup':>10s}")
    rows = [(f, ours_cpu[f], reference_cpu[f]) for f in FAMILIES]
    for name, mine, theirs in [*rows, ("all 84", ours_s, reference_s)]:
        print(f"{name:16s}{mine:9.3f}s{theirs:15.2f}s{theirs / mine:9.0f}x")
    print(f"wall clock: {ours_wall_s:.3f} s against {reference_wall_s:.2f} s")
    print(f"single step, 84 features: {all_ms:.3f} ms median ({all_min_ms:.3f} ms best)")
    print(f"single step, 5 features:  {top5_ms:.4f} ms median ({top5_min_ms:.4f} ms best)")
    if reference_steps != args.steps:
        print(f"(reference timed on {reference_steps} steps, scaled to {args.steps})")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
