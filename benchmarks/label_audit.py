"""Audit the PSV labels: how often does a much stronger search disagree with the default one?

    python benchmarks/label_audit.py --n 200 --seed 0 --json reports/benchmarks/label_audit.json

Draws ``n`` conditions uniformly from the pool of ``params.yaml`` (grid, filters and step
limits), labels each with the default settings (``psv``), then audits every label:

* **unstable** (and failed) — re-solved with the strong search: ``STRONG_FRACTIONS``
  symmetric starts and ``STRONG_PAIRS`` asymmetric (T1, T2) starts (17), first on the
  default mesh with the label search's refinement meshes, then on a mesh of
  ``--strong-intervals`` (36) with the same starts, both searches' best plans resampled
  first. Any certificate found makes the label a *false unstable*.
* **stable** — the certificate is resampled onto a mesh ``--refine`` (2) times finer than
  its own and re-solved from there (then from the default starts on that mesh); it is
  confirmed when the finer problem gives a certificate too and the original plan also
  re-simulates within the bound with a 5× finer integrator step. Otherwise it is a *false
  stable*.

A ``step1`` label is a *false step1* when either strong search finds an executable step 1
(its outcome is stable, or unstable with cause ``step2`` or ``capture_point``).

Rates come with exact (Clopper–Pearson) 95% intervals. Each condition's record is appended to
``--records`` (JSON lines) as it finishes, so an interrupted audit resumes where it stopped.
Conditions run in the seeded draw's order, so the records of a stopped audit hold a uniform
prefix of the draw: ``--prefix`` reports on the longest finished prefix (then ``n`` in the
JSON is its length, and ``n_drawn`` the audit's ``--n``).
"""

from __future__ import annotations

import argparse
import json
import os
import time
from collections import Counter
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
from tqdm import tqdm  # noqa: E402

from step_viability.config import load_params  # noqa: E402
from step_viability.dataset.fingerprint import FINGERPRINT_KEY, labeller_fingerprint  # noqa: E402
from step_viability.dataset.labelling import library_reference, read_library  # noqa: E402
from step_viability.dataset.pool import build_pool, pool_states  # noqa: E402
from step_viability.psv.params import PSVParams  # noqa: E402
from step_viability.robot.model import build_model  # noqa: E402
from step_viability.stats import clopper_pearson  # noqa: E402

STRONG_FRACTIONS = tuple(round(0.1 * i, 1) for i in range(11))
STRONG_PAIRS = ((0.0, 1.0), (1.0, 0.0), (0.0, 0.5), (0.5, 0.0), (1.0, 0.5), (0.5, 1.0))
FINER_INTEGRATOR = 5


def _durations(settings: PSVParams, fractions: tuple[float, ...],
               pairs: tuple[tuple[float, float], ...]) -> list[tuple[float, float]]:
    lo, hi = settings.step_duration
    at = lambda f: lo + f * (hi - lo)  # noqa: E731
    return [(at(f), at(f)) for f in fractions] + [(at(a), at(b)) for a, b in pairs]


def _summary(outcome) -> dict[str, Any]:
    keys = ("status", "cause", "reason", "margin", "violation_step1", "violation_step2",
            "constraint_violation_step1", "constraint_violation_step2",
            "resimulation_error", "T1", "T2", "iterations", "attempts", "certificate_attempt",
            "wall_time_s")
    record = outcome.record()
    return {key: record[key] for key in keys}


def audit_condition(condition_id: int, s1: np.ndarray, settings_json: str, refine: int,
                    strong_intervals: int, library: tuple[str, str] | None) -> dict[str, Any]:
    """Default label of S1 and its audit (see the module docstring)."""
    from step_viability.psv.backend import cached_problem
    from step_viability.psv.search import label_state, refined_settings, solve_psv
    from step_viability.psv.starts import initial_guesses, resampled_guess
    from step_viability.psv.trajectory import resimulate_step

    settings = PSVParams.model_validate_json(settings_json)

    def on_mesh(intervals: int):
        return cached_problem(settings.model_copy(
            update={"intervals_per_step": intervals, "refinement_intervals": ()}))

    default = cached_problem(settings)
    refined = [cached_problem(fine) for fine in refined_settings(settings)]
    start = time.perf_counter()
    outcome = label_state(settings, s1,
                          library=None if library is None else read_library(*library,
                                                                            settings))
    record: dict[str, Any] = {"condition_id": condition_id, "default": _summary(outcome)}
    if outcome.status == "stable":
        mesh = outcome.solution["q1"].shape[1] - 1
        fine = on_mesh(refine * mesh)
        fine_check = solve_psv(fine, s1, [resampled_guess(fine, outcome.solution),
                                          *initial_guesses(fine, s1)])
        finer_resim = resimulate_step(default.model, outcome.solution,
                                      dt=1e-4 / FINER_INTEGRATOR)
        record["audit"] = {"certificate_intervals": mesh, "fine_intervals": refine * mesh,
                           "fine": _summary(fine_check), "finer_integrator_resim": finer_resim}
        record["confirmed"] = bool(fine_check.status == "stable"
                                   and finer_resim <= settings.max_resimulation_error)
    else:
        durations = _durations(settings, STRONG_FRACTIONS, STRONG_PAIRS)
        strong = solve_psv(default, s1, initial_guesses(default, s1, durations), refined)
        record["audit"] = {"strong": _summary(strong)}
        found = strong.status == "stable"
        if not found:
            fine = on_mesh(strong_intervals)
            plans = [o.solution for o in (strong, outcome) if o.solution is not None]
            guesses = [resampled_guess(fine, plan) for plan in plans]
            strong_fine = solve_psv(fine, s1, [*guesses, *initial_guesses(fine, s1, durations)])
            record["audit"]["strong_fine"] = _summary(strong_fine)
            found = strong_fine.status == "stable"
        record["certified_by_audit"] = bool(found)
    record["audit_wall_time_s"] = time.perf_counter() - start - outcome.wall_time_s
    return record


def _read_records(path: Path | None) -> dict[int, dict[str, Any]]:
    if path is None or not path.is_file():
        return {}
    records = {}
    for line in path.read_text().splitlines():
        if line.strip():
            record = json.loads(line)
            records[record["condition_id"]] = record
    return records


def _found_executable_step1(record: dict[str, Any]) -> bool:
    """Whether a strong search of an unstable ``record`` found an executable step 1."""
    return any(audit["status"] == "stable" or audit.get("cause") in ("step2", "capture_point")
               for key, audit in record["audit"].items() if key in ("strong", "strong_fine"))


def report(records: list[dict[str, Any]], settings: PSVParams, refine: int,
           strong_intervals: int, pool_size: int, seed: int) -> dict[str, Any]:
    """The audit's figures (module docstring) from per-condition records."""
    status = Counter(r["default"]["status"] for r in records)
    unstable = [r for r in records if r["default"]["status"] == "unstable"]
    stable = [r for r in records if r["default"]["status"] == "stable"]
    failed = [r for r in records if r["default"]["status"] == "failed"]
    false_unstable = sum(r["certified_by_audit"] for r in unstable)
    false_stable = sum(not r["confirmed"] for r in stable)
    step1 = [r for r in unstable if r["default"].get("cause") == "step1"]
    false_step1 = [r for r in step1 if _found_executable_step1(r)]
    iterations = np.array([r["default"]["iterations"] for r in records])
    times = np.array([r["default"]["wall_time_s"] for r in records])
    decided = status["stable"] + status["unstable"]
    return {
        "n": len(records),
        "seed": seed,
        "pool_size": pool_size,
        "stable": status["stable"],
        "unstable": status["unstable"],
        "failed": status["failed"],
        "stable_fraction": status["stable"] / decided if decided else None,
        "stable_fraction_ci95": clopper_pearson(status["stable"], decided),
        "false_unstable": false_unstable,
        "false_unstable_rate": false_unstable / len(unstable) if unstable else None,
        "false_unstable_rate_ci95": clopper_pearson(false_unstable, len(unstable)),
        "false_stable": false_stable,
        "false_stable_rate": false_stable / len(stable) if stable else None,
        "false_stable_rate_ci95": clopper_pearson(false_stable, len(stable)),
        "step1": len(step1),
        "false_step1": len(false_step1),
        "false_step1_rate": len(false_step1) / len(step1) if step1 else None,
        "false_step1_rate_ci95": clopper_pearson(len(false_step1), len(step1)),
        "false_step1_ids": [r["condition_id"] for r in false_step1],
        "cause_counts": dict(Counter(r["default"].get("cause") for r in unstable)),
        "failed_resolved_by_audit": sum(r["certified_by_audit"] for r in failed),
        "false_unstable_ids": [r["condition_id"] for r in unstable if r["certified_by_audit"]],
        "false_stable_ids": [r["condition_id"] for r in stable if not r["confirmed"]],
        "default_mean_iterations": float(iterations.mean()),
        "default_mean_s": float(times.mean()),
        "default_p95_s": float(np.percentile(times, 95)),
        "audit_mean_s": float(np.mean([r["audit_wall_time_s"] for r in records])),
        "default_settings": settings.model_dump(mode="json"),
        "audit_settings": {
            "strong_fractions": list(STRONG_FRACTIONS),
            "strong_pairs": [list(p) for p in STRONG_PAIRS],
            "starts_per_mesh": len(STRONG_FRACTIONS) + len(STRONG_PAIRS),
            "default_intervals_per_step": settings.intervals_per_step,
            "default_refinement_intervals": list(settings.refinement_intervals),
            "stable_check": f"certificate resampled onto a mesh {refine}x the certificate's "
                            "and re-solved there (then the default starts on that mesh); "
                            f"re-simulation with a {FINER_INTEGRATOR}x finer RK4 step",
            "unstable_check": "the strong starts on the default mesh with the label search's "
                              "refinement meshes, then on a mesh of "
                              f"{strong_intervals} intervals with both searches' best plans "
                              "resampled first",
        },
        "load_average_1min": os.getloadavg()[0],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--n", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--params", type=Path, default=Path("params.yaml"))
    parser.add_argument("--refine", type=int, default=2,
                        help="stable check: fine mesh = refine x the certificate's mesh")
    parser.add_argument("--strong-intervals", type=int, default=36,
                        help="mesh of the strong search's second pass")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--records", type=Path, default=None,
                        help="JSON lines of finished conditions (resume)")
    parser.add_argument("--library", type=Path, default=None,
                        help="the default search's warm-start library (psv.warm_start_library; "
                             "default: the library stage's output)")
    parser.add_argument("--prefix", action="store_true",
                        help="solve nothing: report on the longest finished prefix of the "
                             "draw in --records")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args()
    if args.prefix and args.records is None:
        parser.error("--prefix reads --records: give it")

    params = load_params(args.params)
    # read and checked here, before any work; the workers get its path and digest
    library = library_reference(params.psv,
                                args.library or params.layout(Path(".")).plan_library)
    pool, _ = build_pool(params.dataset.grid, params.dataset.filters, params.psv, build_model())
    rows = np.random.default_rng(args.seed).choice(len(pool), size=args.n, replace=False)
    ids = pool["condition_id"].to_numpy()[rows]
    states = pool_states(pool.take(rows))
    done = _read_records(args.records)
    if args.prefix:
        finished = next((k for k, i in enumerate(ids) if int(i) not in done), len(ids))
        ids, states = ids[:finished], states[:finished]
    todo = [(int(i), s) for i, s in zip(ids, states, strict=True) if int(i) not in done]
    settings_json = params.psv.model_dump_json()
    with ProcessPoolExecutor(args.workers) as executor:
        futures = [executor.submit(audit_condition, i, s, settings_json, args.refine,
                                   args.strong_intervals, library)
                   for i, s in todo]
        for future in tqdm(as_completed(futures), total=len(futures), desc="audit",
                           unit="cond"):
            record = future.result()
            done[record["condition_id"]] = record
            if args.records:
                with args.records.open("a") as handle:
                    handle.write(json.dumps(record) + "\n")
    records = [done[int(i)] for i in np.sort(ids)]
    result = report(records, params.psv, args.refine, args.strong_intervals, len(pool),
                    args.seed)
    result["n_drawn"] = args.n
    result["library_digest"] = None if library is None else library[1]
    result[FINGERPRINT_KEY] = labeller_fingerprint(
        params.psv, params.dataset.grid, args.library or params.layout(Path(".")).plan_library)
    for key in ("n", "stable", "unstable", "failed", "stable_fraction", "false_unstable_rate",
                "false_unstable_rate_ci95", "false_stable_rate", "false_stable_rate_ci95",
                "false_step1_rate", "false_step1_rate_ci95",
                "default_mean_iterations", "default_mean_s"):
        print(f"{key:>26}: {result[key]}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2) + "\n")


if __name__ == "__main__":
    main()
