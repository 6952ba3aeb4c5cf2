"""Latency of the champion from raw series to P(stable): compiled forest, scikit-learn,
the served model over HTTP and the C export, side by side on the same held-out steps.

    python benchmarks/latency.py --n 1000 --json PATH

Held-out steps: planned steps of conditions the champion never saw. First the labelled
conditions of data/labels.parquet left out of the balanced table data/steps.parquet; when
fewer than ``--n``, more conditions are drawn (seeded) from the same border band of the pool
and labelled with the real PSV engine on a LocalCluster (``compute`` of params.yaml; shards
kept in data/benchmark/ so a rerun reuses them). Reported on them:

- in process, one step per call, the same steps in the same order for both paths:
  ``predict_step`` (validation, the champion's features, the flat compiled forest) →
  ``p50_ms``/``p99_ms``; the same validation and features with scikit-learn's
  ``predict_proba`` → ``sklearn_p50_ms``/``sklearn_p99_ms``; ``speedup_p99``; the pyfunc's
  ``predict`` on a one-row DataFrame → ``pyfunc_p50_ms``/``pyfunc_p99_ms``;
- agreement: the flat forest against scikit-learn on every held-out step (``max_abs_diff``);
- HTTP: ``mlflow models serve`` of ``models:/<name>@<alias>`` on 127.0.0.1, one step per
  request → ``http_p50_ms``/``http_p99_ms``;
- C: the export compiled with gcc -O2, labels and probabilities against Python on every
  held-out step, and its time per step (``c_us_per_step``);
- the champion's held-out metrics at its operating point (honest: PSV labels of steps that
  took no part in training, selection or threshold).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import socket
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path
from typing import Any

import mlflow
import numpy as np
import pandas as pd
import pyarrow.parquet as pq

from step_viability.config import load_params
from step_viability.dataset.label_run import label_pool
from step_viability.dataset.selection import CoverageGrid, label_subset
from step_viability.modeling import classification_metrics
from step_viability.serving import embedded, harness
from step_viability.serving.artifact import load_champion
from step_viability.serving.latency import quantiles_ms, sklearn_step_predictor, timings_ms
from step_viability.tracking import tracking_uri

ROOT = Path(__file__).resolve().parents[1]
BENCHMARK_DIR = ROOT / "data" / "benchmark"


def held_out_table(n: int, params_path: Path, seed: int) -> pd.DataFrame:
    """At least ``n`` decided held-out steps (status, label, the series), see the docstring."""
    params = load_params(params_path)
    series = list(params.features.series)
    columns = ["condition_id", "status", "label", *series]
    labels = pq.read_table(ROOT / "data" / "labels.parquet", columns=columns).to_pandas()
    trained = set(pq.read_table(ROOT / "data" / "steps.parquet",
                                columns=["condition_id"])["condition_id"].to_pylist())
    held = labels[~labels["condition_id"].isin(trained) & (labels["status"] != "failed")]
    needed = n - len(held)
    if needed <= 0:
        return held.reset_index(drop=True)
    pool = pq.read_table(ROOT / "data" / "conditions.parquet")
    sampling = params.dataset.label_sampling
    coverage = CoverageGrid.of_pool(pool, params.dataset.coverage_bins)
    candidates = label_subset(pool, len(labels) + 2 * needed, sampling.method,
                              sampling.variable, sampling.value_range, sampling.bins, coverage,
                              seed)
    fresh = np.setdiff1d(candidates, labels["condition_id"].to_numpy())
    # 15% spare for the conditions the solver fails on
    ids = np.sort(np.random.default_rng(seed).choice(
        fresh, min(fresh.size, int(needed * 1.15) + 1), replace=False))
    out = BENCHMARK_DIR / "held_out.parquet"
    label_pool(pool, ids, params.psv, params.dataset.grid, params.compute,
               BENCHMARK_DIR / "shards", out, BENCHMARK_DIR / "timing.parquet")
    extra = pq.read_table(out, columns=columns).to_pandas()
    extra = extra[extra["status"] != "failed"]
    return pd.concat([held, extra], ignore_index=True)


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def http_timings(model_uri: str, rows: list[dict[str, list[float]]],
                 expected: np.ndarray) -> tuple[np.ndarray, float]:
    """Per-request wall time [ms] of ``rows`` posted one by one to a fresh server, and the
    largest difference to the in-process probabilities."""
    port = free_port()
    environment = {**os.environ, "MLFLOW_TRACKING_URI": tracking_uri(ROOT),
                   "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"}
    with tempfile.TemporaryFile() as log:
        server = subprocess.Popen(
            ["mlflow", "models", "serve", "-m", model_uri, "--env-manager", "local",
             "-h", "127.0.0.1", "-p", str(port)], env=environment, stdout=log,
            stderr=subprocess.STDOUT, start_new_session=True)
        url = f"http://127.0.0.1:{port}"
        try:
            for _ in range(360):
                try:
                    if urllib.request.urlopen(f"{url}/health", timeout=5).status == 200:
                        break
                except OSError:
                    time.sleep(0.5)
            else:
                log.seek(0)
                raise RuntimeError(f"server did not start: {log.read().decode()[-2000:]}")
            times, answers = [], []
            for row in rows:
                body = json.dumps({"dataframe_records": [row]}).encode()
                request = urllib.request.Request(f"{url}/invocations", body,
                                                 {"Content-Type": "application/json"})
                start = time.perf_counter_ns()
                with urllib.request.urlopen(request, timeout=30) as response:
                    text = response.read()
                times.append((time.perf_counter_ns() - start) / 1e6)
                answers.append(json.loads(text)["predictions"][0]["p_stable"])
        finally:
            os.killpg(server.pid, 15)
            server.wait(timeout=30)
    return np.array(times), float(np.max(np.abs(np.array(answers) - expected)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=1000, help="held-out steps")
    parser.add_argument("--rounds", type=int, default=3,
                        help="passes over the steps per in-process path (interleaved)")
    parser.add_argument("--http-steps", type=int, default=300)
    parser.add_argument("--params", type=Path, default=ROOT / "params.yaml")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()

    params = load_params(args.params)
    spec, forest = load_champion(ROOT / "models" / "champion")
    classifier = spec.classifier(forest)
    table = held_out_table(args.n, args.params, args.seed).head(args.n)
    steps = [{s: np.asarray(row[s], dtype=np.float64) for s in spec.series}
             for _, row in table.iterrows()]
    y_true = table["label"].to_numpy().astype(int)

    validated = classifier.validated(steps)
    p_fast = classifier.predict_proba(validated)
    X = np.stack([classifier.features(step) for step in validated])
    p_sklearn = forest.predict_proba(X)[:, 1]

    mlflow.set_tracking_uri(tracking_uri(ROOT))
    model_uri = f"models:/{params.champion.model_name}@{params.champion.alias}"
    pyfunc = mlflow.pyfunc.load_model(model_uri)
    frames = [pd.DataFrame([{s: step[s] for s in spec.series}]) for step in steps]
    sklearn_predict = sklearn_step_predictor(classifier, forest)

    times: dict[str, list[np.ndarray]] = {"": [], "sklearn_": [], "pyfunc_": []}
    order = list(range(len(steps)))
    for round_ in range(args.rounds):  # interleaved rounds: drift hits every path alike
        times[""].append(timings_ms(classifier.predict_step, steps, len(steps), round_))
        times["sklearn_"].append(timings_ms(sklearn_predict, steps, len(steps), round_))
        times["pyfunc_"].append(timings_ms(lambda i: pyfunc.predict(frames[i]), order,
                                           len(steps), round_))
    stats = {k: quantiles_ms(np.concatenate(v), k) for k, v in times.items()}

    http_rows = [{s: step[s].tolist() for s in spec.series} for step in steps[:args.http_steps]]
    http_times, http_diff = http_timings(model_uri, http_rows, p_fast[:args.http_steps])

    with tempfile.TemporaryDirectory() as directory:
        embedded.write_c_sources(classifier, directory)
        executable = harness.compile_harness(directory)
        p_c, labels_c = harness.run_harness(executable, validated)
        c_us = harness.time_harness(executable, validated)

    point = classification_metrics(y_true, p_fast, spec.threshold)
    result: dict[str, Any] = {
        "champion": spec.candidate, "columns": list(spec.columns), "threshold": spec.threshold,
        "n_held_out": len(steps),
        "n_from_labels_parquet": int(table["condition_id"].isin(pq.read_table(
            ROOT / "data" / "labels.parquet", columns=["condition_id"])["condition_id"]
            .to_numpy()).sum()),
        "samples_per_step": {"min": int(min(s.shape[1] for s in validated)),
                             "median": float(np.median([s.shape[1] for s in validated])),
                             "max": int(max(s.shape[1] for s in validated))},
        **stats[""], **stats["sklearn_"], **stats["pyfunc_"],
        "speedup_p99": stats["sklearn_"]["sklearn_p99_ms"] / stats[""]["p99_ms"],
        "speedup_p50": stats["sklearn_"]["sklearn_p50_ms"] / stats[""]["p50_ms"],
        "calls_per_path": len(steps) * args.rounds,
        "max_abs_diff_flat_vs_sklearn": float(np.max(np.abs(p_fast - p_sklearn))),
        **quantiles_ms(http_times, "http_"), "http_requests": len(http_times),
        "http_max_abs_diff": http_diff,
        "c_us_per_step": c_us,
        "c_max_abs_diff": float(np.max(np.abs(p_c - p_fast))),
        "c_labels_equal": bool(np.array_equal(labels_c, p_fast > spec.threshold)),
        "held_out_metrics": point,
        "held_out_stable_fraction": float(y_true.mean()),
        "targets": {"p99_ms": 0.5, "speedup_p99": 10.0},
        "machine": {"python": platform.python_version(), "cpu_count": os.cpu_count(),
                    "load_average": os.getloadavg()},
    }
    result["meets_targets"] = bool(result["p99_ms"] <= 0.5 and result["speedup_p99"] >= 10)
    print(json.dumps({k: v for k, v in result.items() if k != "machine"}, indent=2))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2, sort_keys=True) + "\n")


if __name__ == "__main__":
    main()
