"""Which planned step do we store? How far each candidate's label can be read off its series.

    python benchmarks/label_leaks.py --n 300 --seed 0 --json reports/benchmarks/label_leaks.json

Draws ``--n`` states uniformly (seeded) from the pool of ``params.yaml`` (the four filters,
the PSV domain included) and labels each with two designs of the PSV search (cold starts:
the library is a start, not a label rule), in two processes:

* **(a) psv_plan**: the two-phase search (``psv.stored_step: psv_plan``); the stored step is
  the PSV's own plan: the certificate, else the executable step 1 of the plan that decided
  the cause, else the step 1 of least σ₁;
* **(b) label_blind**: step 1 planned alone by least effort plus ``--capture-weight`` ·
  d_cp(S2)², then the PSV criterion applied to that step with step 1 held;
* **(c) state label, label-blind step**: (a)'s label (section 2.2: does a viable step
  exist?) with (b)'s planned step as the stored series (computed from the same rows).

For each candidate, on its decided states with a stored step, and again with the unstable
labels restricted to ``dataset.balance.unstable_causes`` (what the balanced table holds),
each with a stratified bootstrap 95% interval (``modeling.bootstrap``):

* the ROC AUC of the untrained crossing score −e on the 1 kHz series, e as the report's
  ``report.leakage.plan_exceedance`` computes it (and the balanced accuracy of the rule
  "e ≤ 0: stable");
* the ROC AUC of the series length T₁ alone (as a score, and oriented: max(A, 1 − A));
* per class the share of plans with e > −1e-6 (on or beyond a bound);
* the stable fraction and each cause's share (Wilson 95% intervals);
* the initial-state baseline's out-of-fold ROC AUC (the ten numbers of S1, the forest of
  ``model`` and the folds of ``cv`` in params.yaml) on the same states.

``--set KEY=VALUE ...`` changes parameters of ``--params`` (the calibration sweep of
docs/calibration.md); ``--pool`` must then be the pool of those parameters. ``--n-label-blind``
labels (b) only on the first states of the seeded draw (a uniform
sub-sample), so (b) and (c) are measured on fewer states than (a). States run in the draw's
order, so a killed run leaves a uniform prefix. Rows are appended to ``--rows`` (JSON lines)
as they finish, so a killed run resumes. The
JSON records the load average, the settings of each design, the label fingerprint of each
as the cold search (``cold_label_fingerprint``: settings, grid, backend, solver source; the
search without the library) and the git commit.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import time
from multiprocessing import Pool
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
import pyarrow.parquet as pq  # noqa: E402
import yaml  # noqa: E402
from tqdm import tqdm  # noqa: E402

from step_viability.config import ParamsError, parse_params  # noqa: E402
from step_viability.dataset.label_run import label_fingerprint, solver_source_digest  # noqa: E402
from step_viability.dataset.pool import build_pool, pool_states  # noqa: E402
from step_viability.dataset.schema import INITIAL_STATE_COLUMNS  # noqa: E402
from step_viability.modeling.bootstrap import metrics_with_intervals  # noqa: E402
from step_viability.modeling.cross_validation import assign_folds, cross_validate  # noqa: E402
from step_viability.modeling.estimators import make_forest  # noqa: E402
from step_viability.psv.backend import resolve_backend  # noqa: E402
from step_viability.psv.outcome import CAUSES  # noqa: E402
from step_viability.psv.params import PSVParams, cold_search  # noqa: E402
from step_viability.psv.search import label_state  # noqa: E402
from step_viability.psv.trajectory import planned_channels  # noqa: E402
from step_viability.report.leakage import plan_exceedance  # noqa: E402
from step_viability.robot.model import build_model  # noqa: E402
from step_viability.stats import wilson  # noqa: E402
from step_viability.workspace import write_json  # noqa: E402

ON_A_BOUND = -1e-6
DESIGNS = ("psv_plan", "label_blind")
CANDIDATES = {"a_psv_plan": ("psv_plan", "psv_plan"),
              "b_label_blind": ("label_blind", "label_blind"),
              "c_state_label_blind_step": ("psv_plan", "label_blind")}  # (label, series)


def design_settings(base: PSVParams, capture_weight: float) -> dict[str, PSVParams]:
    """The cold-search settings of each design."""
    cold = cold_search(base)
    return {"psv_plan": cold.model_copy(update={"stored_step": "psv_plan",
                                                "planner_capture_weight": 0.0}),
            "label_blind": cold.model_copy(update={"stored_step": "label_blind",
                                                   "planner_capture_weight": capture_weight})}


def label_one(task: tuple[int, list[float], dict[str, str]]) -> dict[str, Any]:
    """The outcomes of one state under the designs of ``settings_json`` (design → settings),
    with the crossing e and T₁ of each stored step."""
    condition_id, s1, settings_json = task
    model = build_model()
    row: dict[str, Any] = {"condition_id": condition_id, "S1": s1, "settings": settings_json}
    for design, text in settings_json.items():
        settings = PSVParams.model_validate_json(text)
        outcome = label_state(settings, np.array(s1))
        record = outcome.record()
        e = None
        if outcome.solution is not None:
            channels = planned_channels(model, outcome.solution)
            e = plan_exceedance(channels["Q3"], channels["CoM_y"], settings.trunk_range,
                                settings.min_com_height)
        row[design] = {"status": outcome.status, "cause": outcome.cause,
                       "reason": outcome.reason, "e": e,
                       "T1": None if math.isnan(record["T1"]) else record["T1"],
                       "violation_step1": record["violation_step1"],
                       "violation_step2": record["violation_step2"],
                       "margin": record["margin"], "iterations": outcome.iterations,
                       "wall_time_s": outcome.wall_time_s}
    return row


def initial_state_auc(states: np.ndarray, y: np.ndarray, params: Any) -> dict[str, Any] | None:
    """The out-of-fold metrics (ROC AUC with its interval) of the forest of ``model`` on
    the ten numbers of S1; None when a class has fewer rows than folds."""
    if min(np.sum(y == 1), np.sum(y == 0)) < params.cv.n_splits:
        return None
    X = pd.DataFrame(states, columns=list(INITIAL_STATE_COLUMNS))
    folds = assign_folds(y, params.cv)
    oof = cross_validate(X, y, make_forest(params.model), folds).oof
    return metrics_with_intervals(oof["y_true"].to_numpy(), oof["p_stable"].to_numpy(), 0.5,
                                  1000, 0, names=("roc_auc",))


def candidate_summary(rows: list[dict[str, Any]], label_design: str, series_design: str,
                      params: Any, n_boot: int, seed: int,
                      unstable_causes: tuple[str, ...] = CAUSES) -> dict[str, Any]:
    """The leak figures of one candidate (module docstring), its unstable labels restricted
    to ``unstable_causes`` (the balanced table's view: ``dataset.balance``)."""
    kept = [r for r in rows if label_design in r and series_design in r
            and r[label_design]["status"] in ("stable", "unstable")
            and (r[label_design]["status"] == "stable"
                 or r[label_design]["cause"] in unstable_causes)
            and r[series_design]["e"] is not None]
    y = np.array([r[label_design]["status"] == "stable" for r in kept], dtype=int)
    e = np.array([r[series_design]["e"] for r in kept], dtype=float)
    t1 = np.array([r[series_design]["T1"] for r in kept], dtype=float)
    n_stable = int(y.sum())
    causes = [r[label_design]["cause"] for r in kept if r[label_design]["status"] == "unstable"]
    summary: dict[str, Any] = {
        "label": label_design, "series": series_design,
        "unstable_causes": list(unstable_causes), "n": len(kept),
        "n_stable": n_stable, "n_unstable": len(kept) - n_stable,
        "stable_fraction": n_stable / len(kept) if kept else None,
        "stable_fraction_ci95": wilson(n_stable, len(kept)),
        "cause_share_of_decided": {cause: {"n": causes.count(cause),
                                           "share": causes.count(cause) / len(kept),
                                           "ci95": wilson(causes.count(cause), len(kept))}
                                   for cause in CAUSES} if kept else {},
        "on_a_bound_share": {name: float(np.mean(e[y == label] > ON_A_BOUND))
                             for name, label in (("stable", 1), ("unstable", 0))
                             if np.any(y == label)},
    }
    if 0 < n_stable < len(kept):
        crossing = metrics_with_intervals(y, -e, 0.0, n_boot, seed,
                                          names=("roc_auc", "balanced_accuracy"))
        length = metrics_with_intervals(y, t1, float(np.median(t1)), n_boot, seed,
                                        names=("roc_auc",))
        summary |= {
            "crossing_roc_auc": crossing["roc_auc"],
            "crossing_roc_auc_ci95": crossing["roc_auc_ci95"],
            "crossing_rule_balanced_accuracy": crossing["balanced_accuracy"],
            "length_roc_auc": length["roc_auc"],
            "length_roc_auc_ci95": length["roc_auc_ci95"],
            "length_roc_auc_oriented": max(length["roc_auc"], 1 - length["roc_auc"]),
            "initial_state_oof": initial_state_auc(
                np.array([r["S1"] for r in kept]), y, params),
        }
    return summary


def params_with(path: Path, settings: list[str]) -> Any:
    """The parameters of ``path`` with each ``KEY=VALUE`` of ``settings`` set (a dotted key,
    a YAML value: ``psv.step_duration=[0.2,0.45]``), validated as params.yaml is."""
    data = yaml.safe_load(path.read_text())
    for pair in settings:
        key, sep, value = pair.partition("=")
        if not sep:
            raise ParamsError(f"--set takes KEY=VALUE, got {pair!r}")
        *parents, leaf = key.split(".")
        section = data
        for name in parents:
            section = section.setdefault(name, {})
        section[leaf] = yaml.safe_load(value)
    return parse_params(data, f"{path} with --set {' '.join(settings)}")


def git_commit() -> str | None:
    out = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True)
    return out.stdout.strip() or None


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=300)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--params", type=Path, default=Path("params.yaml"))
    parser.add_argument("--set", nargs="+", default=[], metavar="KEY=VALUE",
                        help="parameters changed from --params, e.g. "
                        "psv.step_duration=[0.2,0.45] dataset.filters.capture_step_time=0.15")
    parser.add_argument("--pool", type=Path, default=None,
                        help="the conditions stage's pool (default: built from params.yaml)")
    parser.add_argument("--capture-weight", type=float, default=10.0,
                        help="the label-blind planner's weight of d_cp(S2)^2 [1/m^2]")
    parser.add_argument("--rows", type=Path, default=Path("data/benchmarks/label_leaks.jsonl"))
    parser.add_argument("--n-label-blind", type=int, default=None,
                        help="label the label-blind design on the first this many states of "
                        "the draw only (a uniform sub-sample; default: all --n)")
    parser.add_argument("--processes", type=int, default=2)
    parser.add_argument("--n-boot", type=int, default=1000)
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    if args.n < 1 or args.capture_weight <= 0:
        parser.error("--n must be >= 1 and --capture-weight > 0")

    try:
        params = params_with(args.params, args.set)
    except ParamsError as error:
        parser.error(str(error))
    settings = design_settings(params.psv, args.capture_weight)
    if args.pool is not None:
        pool = pq.read_table(args.pool)
    else:
        pool, _ = build_pool(params.dataset.grid, params.dataset.filters, params.psv,
                             build_model())
    rng = np.random.default_rng(args.seed)
    drawn = rng.choice(len(pool), size=min(args.n, len(pool)), replace=False)  # draw order
    n_blind = len(drawn) if args.n_label_blind is None else min(args.n_label_blind, len(drawn))
    rows_table = pool.take(drawn)
    ids = rows_table["condition_id"].to_numpy().tolist()
    states = pool_states(rows_table).tolist()

    args.rows.parent.mkdir(parents=True, exist_ok=True)
    settings_json = {name: s.model_dump_json() for name, s in settings.items()}
    done: dict[int, dict[str, Any]] = {}
    if args.rows.exists():
        for line in args.rows.read_text().splitlines():
            row = json.loads(line)
            kept = {d: row[d] for d in DESIGNS
                    if d in row and row["settings"].get(d) == settings_json[d]}
            if kept:
                merged = done.setdefault(row["condition_id"], {
                    "condition_id": row["condition_id"], "S1": row["S1"], "settings": {}})
                merged.update(kept)
                merged["settings"] |= {d: settings_json[d] for d in kept}
    tasks = []
    for k, (i, s) in enumerate(zip(ids, states, strict=True)):
        wanted = DESIGNS if k < n_blind else ("psv_plan",)
        missing = {d: settings_json[d] for d in wanted if d not in done.get(i, {})}
        if missing:
            tasks.append((i, s, missing))
    clock = time.perf_counter()
    with args.rows.open("a") as out, Pool(args.processes) as workers:
        for row in tqdm(workers.imap(label_one, tasks), total=len(tasks),
                        desc="label_leaks", unit="state"):
            out.write(json.dumps(row) + "\n")
            out.flush()
            merged = done.setdefault(row["condition_id"], {
                "condition_id": row["condition_id"], "S1": row["S1"], "settings": {}})
            merged.update({d: row[d] for d in row["settings"]})
            merged["settings"] |= row["settings"]
    rows = [done[i] for i in ids]
    # (b) on the draw's first n_blind states only: a uniform sub-sample (a state past it may
    # hold a label-blind outcome from a run with a larger --n-label-blind)
    rows = [r if k < n_blind else {d: v for d, v in r.items() if d != "label_blind"}
            for k, r in enumerate(rows)]
    balanced = tuple(params.dataset.balance.unstable_causes)
    result: dict[str, Any] = {
        "n": len(rows), "n_label_blind": n_blind, "seed": args.seed, "pool_size": len(pool),
        "set": args.set, "filters": params.dataset.filters.model_dump(),
        "capture_weight": args.capture_weight, "search": "cold",
        "wall_time_s": time.perf_counter() - clock,
        "load_average_1min": os.getloadavg()[0], "git_commit": git_commit(),
        "failed": {design: sum(r[design]["status"] == "failed" for r in rows if design in r)
                   for design in DESIGNS},
        "mean_iterations": {design: float(np.mean([r[design]["iterations"]
                                                   for r in rows if design in r]))
                            for design in DESIGNS},
        "candidates": {name: candidate_summary(rows, label, series, params, args.n_boot,
                                               args.seed)
                       for name, (label, series) in CANDIDATES.items()},
        "candidates_balanced_causes": {
            name: candidate_summary(rows, label, series, params, args.n_boot, args.seed,
                                    balanced)
            for name, (label, series) in CANDIDATES.items()},
        "psv": {name: json.loads(text) for name, text in settings_json.items()},
        "cold_label_fingerprint": {name: label_fingerprint(s, params.dataset.grid,
                                                           resolve_backend())
                                   for name, s in settings.items()},
        "solver_source_sha256": solver_source_digest(),
    }
    for name, summary in [*result["candidates"].items(),
                          *((f"{n} ({'+'.join(balanced)})", c)
                            for n, c in result["candidates_balanced_causes"].items())]:
        print(f"{name:>26}: n {summary['n']}, stable {summary['stable_fraction']}, "
              f"crossing AUC {summary.get('crossing_roc_auc')}, "
              f"length AUC {summary.get('length_roc_auc')}, on a bound "
              f"{summary['on_a_bound_share']}")
    if args.json:
        write_json(result, args.json, sort_keys=False)


if __name__ == "__main__":
    main()
