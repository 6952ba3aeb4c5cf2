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
  ``predict_proba`` → ``sklearn_p50_ms``/``sklearn_p99_ms``; ``speedup_p99``; the
  registered pyfunc's ``predict`` on a one-row DataFrame, with the code the model carries
  (``serve.forget_package_modules``) → ``pyfunc_p50_ms``/``pyfunc_p99_ms``;
- agreement: the flat forest against scikit-learn on every held-out step (``max_abs_diff``);
  HTTP and C against the classifier's answer (``StepClassifier.answer``: 0 and not stable
  outside the domain), ``n_out_of_domain`` held-out steps outside it;
- HTTP: ``models:/<name>@<alias>`` (the active profile's alias) served on 127.0.0.1 by the
  documented launcher (``python -m step_viability.serving.serve --workers W``;
  ``--server mlflow`` for ``mlflow models serve``), one step per request on a new
  connection: sequentially
  (``--http-steps``, after 20 untimed requests) → ``http_p50_ms``/``http_p99_ms``; then
  ``--clients`` concurrent clients of ``--requests`` requests each →
  ``http_concurrent_rps``, ``http_concurrent_p50_ms``/``http_concurrent_p99_ms``; the
  clients run in this process, on the same cores as the server;
- C: the export compiled with gcc (``c_export.harness.compile_harness``: its
  ``COMPILE_FLAGS`` and ``DEFAULT_CFLAGS``), labels, probabilities and in-domain flags against
  Python on every held-out step, and its time per step (``c_us_per_step``);
- the champion's held-out metrics at its operating point, of the served answer (honest: PSV
  labels of steps that took no part in training, selection or threshold);
- the load average (``os.getloadavg()``) at the start and the end, printed with the rest:
  the machine is shared, and a figure means little without it.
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
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import mlflow
import numpy as np
import pandas as pd
import pyarrow.parquet as pq

from step_viability.config import load_params
from step_viability.dataset.label_run import label_pool
from step_viability.dataset.selection import CoverageGrid, label_subset
from step_viability.modeling.metrics import classification_metrics
from step_viability.serving.artifact import load_champion
from step_viability.serving.c_export import harness
from step_viability.serving.c_export.sources import write_c_sources
from step_viability.serving.latency import quantiles_ms, sklearn_step_predictor, timings_ms
from step_viability.serving.registry import model_uri as registry_uri
from step_viability.serving.registry import profile_alias
from step_viability.serving.serve import forget_package_modules
from step_viability.tracking.store import tracking_uri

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
               BENCHMARK_DIR / "shards", out, BENCHMARK_DIR / "timing.parquet",
               library_path=params.layout(ROOT).plan_library)
    extra = pq.read_table(out, columns=columns).to_pandas()
    extra = extra[extra["status"] != "failed"]
    return pd.concat([held, extra], ignore_index=True)


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def serve_command(server: str, model_uri: str, port: int, workers: int) -> list[str]:
    """The documented launcher (``launcher``: ``python -m step_viability.serving.serve``,
    MLflow's app behind the request guard) or ``mlflow models serve`` (``mlflow``)."""
    common = ["-m", model_uri, "-h", "127.0.0.1", "-p", str(port), "--workers", str(workers)]
    if server == "launcher":
        return [sys.executable, "-m", "step_viability.serving.serve", *common]
    return ["mlflow", "models", "serve", *common, "--env-manager", "local"]


@contextmanager
def served(server: str, model_uri: str, workers: int) -> Iterator[str]:
    """The base URL of a fresh server of ``model_uri`` (:func:`serve_command`) on a free
    loopback port, stopped on exit."""
    port = free_port()
    environment = {**os.environ, "MLFLOW_TRACKING_URI": tracking_uri(ROOT),
                   "PATH": f"{Path(sys.executable).parent}{os.pathsep}{os.environ['PATH']}"}
    with tempfile.TemporaryFile() as log:
        process = subprocess.Popen(serve_command(server, model_uri, port, workers),
                                   env=environment, stdout=log, stderr=subprocess.STDOUT,
                                   start_new_session=True)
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
            yield url
        finally:
            os.killpg(process.pid, 15)
            process.wait(timeout=30)


def post_step(url: str, body: bytes) -> tuple[float, float]:
    """Wall time [ms] of one request (a new connection, as curl makes) and its p_stable."""
    request = urllib.request.Request(f"{url}/invocations", body,
                                     {"Content-Type": "application/json"})
    start = time.perf_counter_ns()
    with urllib.request.urlopen(request, timeout=60) as response:
        text = response.read()
    elapsed = (time.perf_counter_ns() - start) / 1e6
    return elapsed, json.loads(text)["predictions"][0]["p_stable"]


def sequential_timings(url: str, bodies: list[bytes], expected: np.ndarray,
                       warm_up: int = 20) -> tuple[np.ndarray, float]:
    """Per-request wall time [ms] of ``bodies`` (one step each) posted one by one, after
    ``warm_up`` untimed ones (each worker's first requests pay for lazy imports), and the
    largest difference to the in-process probabilities ``expected``."""
    for body in bodies[:warm_up]:
        post_step(url, body)
    answers = [post_step(url, body) for body in bodies]
    return (np.array([t for t, _ in answers]),
            float(np.max(np.abs(np.array([p for _, p in answers]) - expected))))


def concurrent_timings(url: str, bodies: list[bytes], clients: int,
                       requests: int) -> tuple[np.ndarray, float]:
    """``clients`` threads, each posting ``requests`` steps one after the other (client k
    starts at step k·requests, cycling): every request's wall time [ms] and the requests
    per second over the whole run. A bounded load: at most ``clients`` requests in flight."""
    def client(k: int) -> list[float]:
        return [post_step(url, bodies[(k * requests + j) % len(bodies)])[0]
                for j in range(requests)]

    with ThreadPoolExecutor(clients) as pool:
        start = time.perf_counter()
        times = list(pool.map(client, range(clients)))
        wall = time.perf_counter() - start
    return np.concatenate(times), clients * requests / wall


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=1000, help="held-out steps")
    parser.add_argument("--rounds", type=int, default=3,
                        help="passes over the steps per in-process path (interleaved)")
    parser.add_argument("--http-steps", type=int, default=300,
                        help="requests of the sequential HTTP run (one step each)")
    parser.add_argument("--server", choices=("launcher", "mlflow"), default="launcher",
                        help="python -m step_viability.serving.serve (documented) or "
                        "mlflow models serve")
    parser.add_argument("--http-workers", type=int, default=2, help="server processes")
    parser.add_argument("--clients", type=int, default=4,
                        help="concurrent clients of the concurrent HTTP run")
    parser.add_argument("--requests", type=int, default=150,
                        help="requests per client of the concurrent HTTP run")
    parser.add_argument("--params", type=Path, default=ROOT / "params.yaml")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    load_start = os.getloadavg()

    params = load_params(args.params)
    manifest, forest = load_champion(ROOT / "models" / "champion")
    classifier = manifest.classifier(forest)
    table = held_out_table(args.n, args.params, args.seed).head(args.n)
    steps = [{s: np.asarray(row[s], dtype=np.float64) for s in manifest.series}
             for _, row in table.iterrows()]
    y_true = table["label"].to_numpy().astype(int)

    validated = classifier.validated(steps)
    p_fast = classifier.predict_proba(validated)  # the forest, unchecked: against scikit-learn
    answers = classifier.answer(validated)        # what every served path must answer
    p_answer = np.array([a.p_stable for a in answers])
    X = np.stack([classifier.features(step) for step in validated])
    p_sklearn = forest.predict_proba(X)[:, 1]

    mlflow.set_tracking_uri(tracking_uri(ROOT))
    # the active profile's alias, as the register stage set it for models/champion
    model_uri = registry_uri(params.champion.model_name,
                             alias=profile_alias(params.champion.alias, params.profile))
    forget_package_modules()  # the registered model runs the code it carries
    pyfunc = mlflow.pyfunc.load_model(model_uri)
    frames = [pd.DataFrame([{s: step[s] for s in manifest.series}]) for step in steps]
    sklearn_predict = sklearn_step_predictor(classifier, forest)

    times: dict[str, list[np.ndarray]] = {"": [], "sklearn_": [], "pyfunc_": []}
    order = list(range(len(steps)))
    for round_ in range(args.rounds):  # interleaved rounds: drift hits every path alike
        times[""].append(timings_ms(classifier.predict_step, steps, len(steps), round_))
        times["sklearn_"].append(timings_ms(sklearn_predict, steps, len(steps), round_))
        times["pyfunc_"].append(timings_ms(lambda i: pyfunc.predict(frames[i]), order,
                                           len(steps), round_))
    stats = {k: quantiles_ms(np.concatenate(v), k) for k, v in times.items()}

    bodies = [json.dumps({"dataframe_records": [{s: step[s].tolist() for s in manifest.series}]})
              .encode() for step in steps]
    with served(args.server, model_uri, args.http_workers) as url:
        http_times, http_diff = sequential_timings(url, bodies[:args.http_steps],
                                                   p_answer[:args.http_steps])
        concurrent_times, concurrent_rps = concurrent_timings(url, bodies, args.clients,
                                                              args.requests)

    with tempfile.TemporaryDirectory() as directory:
        write_c_sources(classifier, directory)
        executable = harness.compile_harness(directory)
        c_answers = harness.harness_answers(executable, validated)
        c_us = harness.time_harness(executable, validated)

    point = classification_metrics(y_true, p_answer, manifest.threshold)
    result: dict[str, Any] = {
        "champion": manifest.candidate, "columns": list(manifest.columns),
        "threshold": manifest.threshold,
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
        "http_server": args.server, "http_workers": args.http_workers,
        **quantiles_ms(http_times, "http_"), "http_requests": len(http_times),
        "http_max_abs_diff": http_diff,
        **quantiles_ms(concurrent_times, "http_concurrent_"),
        "http_concurrent_rps": concurrent_rps, "http_concurrent_clients": args.clients,
        "http_concurrent_requests": int(concurrent_times.size),
        "c_us_per_step": c_us,
        **{f"c_{key}": value for key, value in harness.agreement(c_answers, answers).items()},
        "held_out_metrics": point,
        "held_out_stable_fraction": float(y_true.mean()),
        "targets": {"p99_ms": 0.5, "speedup_p99": 10.0},
        "machine": {"python": platform.python_version(), "cpu_count": os.cpu_count(),
                    "load_average_start": load_start, "load_average": os.getloadavg()},
    }
    result["meets_targets"] = bool(result["p99_ms"] <= 0.5 and result["speedup_p99"] >= 10)
    print(json.dumps(result, indent=2))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2, sort_keys=True) + "\n")


if __name__ == "__main__":
    main()
