"""Could the certificate search stop after its first start? Start 1 alone on labelled rows.

    python benchmarks/early_exit.py --n 150 --json reports/benchmarks/early_exit.json

Unstable labels cost about three times the iterations of stable ones because every start of
``initial_guess_fractions`` is tried. A stopping rule "start 1 converged with fall slack
v > τ (or margin m ≥ μ): label unstable now" would save most of that, and is safe only if no
row that a later start certifies looks like that after start 1. This reruns start 1 alone
(with its mesh refinement, :func:`~step_viability.psv.search.solve_psv` with one guess) on

* the *rescued* rows of ``data/labels.parquet``: stable, certified by a later start (the
  certificate's attempt is not the first start or its refinement: start 1 alone does not
  give a certificate here);
* up to ``n`` unstable rows, drawn with ``--seed``;

and reports, for thresholds τ of the fall slack and μ of the margin, how many rescued rows
start 1 would have wrongly stopped on (false unstable labels the rule would add) against the
share of unstable rows it would stop early on (the saving). Two processes.
"""

from __future__ import annotations

import argparse
import os
from multiprocessing import Pool
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import pyarrow.parquet as pq  # noqa: E402
from tqdm import tqdm  # noqa: E402

from step_viability.config import load_params  # noqa: E402
from step_viability.dataset.schema import INITIAL_STATE_COLUMNS  # noqa: E402
from step_viability.psv.backend import cached_problem  # noqa: E402
from step_viability.psv.params import PSVParams  # noqa: E402
from step_viability.psv.search import refined_settings, solve_psv  # noqa: E402
from step_viability.psv.starts import initial_guesses  # noqa: E402
from step_viability.workspace import write_json  # noqa: E402

SLACK_THRESHOLDS = (0.01, 0.02, 0.05, 0.1, 0.2, 0.3)
MARGIN_THRESHOLDS = (-0.05, -0.01, -0.002)


def first_start(task: tuple[PSVParams, dict[str, Any]]) -> dict[str, Any]:
    """Start 1 of the search (and its refinement) on one labelled row."""
    settings, row = task
    problem = cached_problem(settings)
    s1 = np.array([row[c] for c in INITIAL_STATE_COLUMNS])
    outcome = solve_psv(problem, s1, guesses=initial_guesses(problem, s1)[:1],
                        refined=[cached_problem(f) for f in refined_settings(settings)])
    record = outcome.record()
    return {"condition_id": int(row["condition_id"]), "label": row["status"],
            "start1_status": record["status"], "start1_violation": record["violation_step1"],
            "start1_margin": record["margin"], "start1_iterations": int(record["iterations"]),
            "search_iterations": int(row["iterations"])}


def rule_table(rows: list[dict[str, Any]], column: str, thresholds: tuple[float, ...],
               above: bool) -> list[dict[str, Any]]:
    """Per threshold: rescued rows the rule would stop on, unstable rows it would stop on."""
    def stops(r: dict[str, Any], t: float) -> bool:
        value = r[column]
        return r["start1_status"] == "unstable" and value is not None and (
            value > t if above else value >= t)

    rescued = [r for r in rows if r["label"] == "stable" and r["start1_status"] != "stable"]
    unstable = [r for r in rows if r["label"] == "unstable"]
    return [{"threshold": t,
             "rescued_stopped": sum(stops(r, t) for r in rescued), "n_rescued": len(rescued),
             "unstable_stopped_fraction": (sum(stops(r, t) for r in unstable)
                                           / max(1, len(unstable)))}
            for t in thresholds]


def first_starts(settings: PSVParams, rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """:func:`first_start` on every row, in two processes."""
    with Pool(2) as pool:
        return list(tqdm(pool.imap(first_start, [(settings, r) for r in rows], chunksize=2),
                         total=len(rows), desc="start 1", unit="cond"))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=150, help="unstable rows to rerun")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--params", type=Path, default=Path("params.yaml"))
    parser.add_argument("--labels", type=Path, default=Path("data/labels.parquet"))
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()

    settings = load_params(args.params).psv
    columns = ["condition_id", "status", "certificate_attempt", "iterations",
               *INITIAL_STATE_COLUMNS]
    table = pq.read_table(args.labels, columns=columns).to_pandas()
    stable = table[table.status == "stable"]
    later = stable[stable.certificate_attempt >= 2]  # start 1's refinement is attempt 2
    unstable = table[table.status == "unstable"]
    unstable = unstable.sample(min(args.n, len(unstable)), random_state=args.seed)
    results = first_starts(settings, [*later.to_dict("records"), *unstable.to_dict("records")])
    rescued = [r for r in results if r["label"] == "stable" and r["start1_status"] != "stable"]
    unstable_rows = [r for r in results if r["label"] == "unstable"]
    result = {
        "labels": str(args.labels), "n_labelled": len(table), "n_stable": len(stable),
        "n_certified_after_attempt_1": len(later), "n_rescued": len(rescued),
        "n_unstable_rerun": len(unstable_rows),
        "mean_search_iterations_unstable": float(np.mean(
            [r["search_iterations"] for r in unstable_rows])),
        "mean_start1_iterations_unstable": float(np.mean(
            [r["start1_iterations"] for r in unstable_rows])),
        "fall_slack_rule": rule_table(results, "start1_violation", SLACK_THRESHOLDS, True),
        "margin_rule": rule_table(results, "start1_margin", MARGIN_THRESHOLDS, False),
        "rows": results,
    }
    for name in ("fall_slack_rule", "margin_rule"):
        for line in result[name]:
            print(f"{name} {line['threshold']:>7}: rescued stopped {line['rescued_stopped']}"
                  f"/{line['n_rescued']}, unstable stopped "
                  f"{line['unstable_stopped_fraction']:.2f}")
    if args.json:
        write_json(result, args.json, sort_keys=False)


if __name__ == "__main__":
    main()
