"""The warm-start library of the PSV search: the nearest plan, its draw, the real solver
started from it, and the Dask run that builds it and labels with it."""

from __future__ import annotations

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq
import pytest

from conftest import tiny_params
from step_viability.compute.faults import FAULT_DIR_ENV, FAULTS_ENV
from step_viability.compute.params import ComputeParams
from step_viability.config import Params
from step_viability.dataset.grid import closure_q5
from step_viability.dataset.label_run import (
    build_plan_library,
    label_fingerprint,
    label_pool,
    library_report,
)
from step_viability.dataset.labelling import library_for, library_reference, read_library
from step_viability.dataset.pool import build_pool, pool_states
from step_viability.dataset.schema import INITIAL_STATE_COLUMNS, LIBRARY_SCHEMA
from step_viability.dataset.selection import label_subset, library_subset
from step_viability.psv import search
from step_viability.psv.backend import cached_problem
from step_viability.psv.certificate import NO_PLAN, check_plan
from step_viability.psv.library import (
    PlanLibrary,
    distance_scale,
    library_of,
    warm_starts_of,
)
from step_viability.psv.outcome import PSVOutcome
from step_viability.psv.params import PSVParams, cold_search
from step_viability.psv.search import build_library, label_state, solve_psv
from step_viability.psv.starts import initial_guesses
from step_viability.robot.model import build_model
from step_viability.robot.parameters import RABBIT
from step_viability.workspace import write_table


def _state(q1: float, q2: float, q3: float, q4: float, speeds: list[float]) -> np.ndarray:
    return np.array([q1, q2, q3, q4, closure_q5(q1, q2, q4, RABBIT.l), *speeds])


VIABLE = _state(0.0, 0.314, 0.0, 0.0, [-1.0] * 5)
NEIGHBOUR = _state(0.0, 0.314, 0.1, 0.0, [-1.5] * 5)


def test_nearest_is_the_scaled_l1_nearest_and_the_lowest_index_on_a_tie() -> None:
    states = np.zeros((4, 10))
    states[0, 0] = 0.5    # near in the widely spread coordinate 0 ...
    states[1, 5] = 0.3    # ... nearer unscaled, but far in the narrow coordinate 5
    states[2, 0] = 10.0
    states[3, 0] = 0.5    # a tie with row 0
    library = PlanLibrary(states=states, plans=np.arange(4.0)[:, None],
                          scale=distance_scale(states))
    query = np.zeros(10)
    assert np.argmin(np.abs(states - query).sum(axis=1)) == 1  # unscaled L1 picks row 1
    assert np.argmin(((states - query) ** 2).sum(axis=1)) == 1  # so does L2
    assert library.nearest(query) == 0
    assert library.start_for(query)[0] == 0.0
    # a library state starts from its nearest other state, never from its own plan
    own = (np.abs(states - states[2]) / library.scale).sum(axis=1)
    own[2] = np.inf
    assert library.nearest(states[2]) == int(np.argmin(own)) != 2
    alone = PlanLibrary(states=states[:1], plans=np.ones((1, 1)), scale=np.ones(10))
    assert alone.nearest(states[0]) == 0  # nothing else to start from


def test_distance_scale_is_the_standard_deviation_and_one_for_a_constant_coordinate() -> None:
    states = np.array([[0.0, 1.0], [2.0, 1.0]])
    assert distance_scale(states).tolist() == [1.0, 1.0]
    assert distance_scale(np.array([[0.0, 5.0], [4.0, 5.0]])).tolist() == [2.0, 1.0]


def test_an_empty_or_misshapen_library_is_refused() -> None:
    with pytest.raises(ValueError, match="at least one certified plan"):
        PlanLibrary(states=np.zeros((0, 10)), plans=np.zeros((0, 3)), scale=np.ones(10))
    with pytest.raises(ValueError, match="one plan per state"):
        PlanLibrary(states=np.zeros((2, 10)), plans=np.zeros((1, 3)), scale=np.ones(10))
    with pytest.raises(ValueError, match="no certified plan .*psv.warm_start_library"):
        library_of(np.zeros((2, 10)), [None, None])


def _library_file(path, plans: list[list[float] | None], error: str | None = None) -> None:
    rows = [{"condition_id": i, **{name: float(i) for name in INITIAL_STATE_COLUMNS},
             "status": "stable" if plan is not None else "unstable", "plan": plan,
             "error": error if plan is None else None} for i, plan in enumerate(plans)]
    write_table(pa.Table.from_pylist(rows, LIBRARY_SCHEMA), path, LIBRARY_SCHEMA)


def test_the_library_digest_names_its_plans_not_its_file(tmp_path) -> None:
    """The label fingerprint's library digest: the same states and plans give the same
    digest whatever else the file holds; another plan gives another; a file without plans,
    or none at all, stops before any work; a worker refuses a file with another digest."""
    settings = PSVParams(warm_start_library=3)
    first, second, other = tmp_path / "a.parquet", tmp_path / "b.parquet", tmp_path / "c.parquet"
    _library_file(first, [[1.0, 2.0], None, [3.0, 4.0]])
    _library_file(second, [[1.0, 2.0], None, [3.0, 4.0]], error="another text")
    _library_file(other, [[1.0, 2.0], None, [3.0, 4.5]])
    digests = [library_reference(settings, p)[1] for p in (first, second, other)]
    assert digests[0] == digests[1] != digests[2]
    assert library_reference(PSVParams(), first) is None
    _library_file(tmp_path / "empty.parquet", [None, None])
    with pytest.raises(ValueError, match="no certified plan"):
        library_reference(settings, tmp_path / "empty.parquet")
    with pytest.raises(FileNotFoundError, match="dvc repro library"):
        library_reference(settings, tmp_path / "missing.parquet")
    with pytest.raises(ValueError, match="not the one this run was fingerprinted with"):
        read_library(str(first), digests[2], settings)
    loaded = read_library(str(first), digests[0], settings)
    assert loaded.plans.tolist() == [[1.0, 2.0], [3.0, 4.0]]


def test_the_library_shards_keep_their_fingerprint_whatever_the_warm_starts() -> None:
    """The library states are labelled with the cold search, so the sizes of the draws and
    the warm-start limit do not discard their shards; another search setting does."""
    grid = Params.model_validate(tiny_params()).dataset.grid
    base = PSVParams()
    changed = [base.model_copy(update=update) for update in (
        {"warm_start_library": 200}, {"warm_start_max_iter": 300})]
    fingerprints = {label_fingerprint(cold_search(psv), grid, "sx") for psv in [base, *changed]}
    assert len(fingerprints) == 1
    assert label_fingerprint(cold_search(base.model_copy(update={"max_iter": 300})), grid,
                             "sx") not in fingerprints


def test_library_draw_is_seeded_sorted_capped_and_not_the_label_sample() -> None:
    params = Params.model_validate(tiny_params())
    pool, _ = build_pool(params.dataset.grid, params.dataset.filters, params.psv, build_model())
    first, again = library_subset(pool, 5, seed=0), library_subset(pool, 5, seed=0)
    assert first.tolist() == again.tolist() == sorted(first.tolist())
    assert len(set(first.tolist())) == 5
    assert library_subset(pool, 5, seed=1).tolist() != first.tolist()
    sample = label_subset(pool, 5, "uniform", "S1_dCoM_y", (-0.6, -0.2), 2, None, 0)
    assert sorted(sample.tolist()) != first.tolist()  # its own random stream
    assert len(library_subset(pool, len(pool) + 10, seed=0)) == len(pool)


def test_the_library_keeps_the_plans_of_the_stable_rows() -> None:
    """Stable rows give the plans (``warm_start_library``); without it no library; a
    library asked for without a certified plan stops, naming its parameter."""
    states = np.arange(40, dtype=float).reshape(4, 10)
    statuses = ["stable", "unstable", "stable", "failed"]
    plans = [np.array([1.0]), np.array([2.0]), None, None]
    library = warm_starts_of(PSVParams(warm_start_library=4), states, statuses, plans)
    assert library.plans.tolist() == [[1.0]] and library.states[:, 0].tolist() == [0.0]
    assert warm_starts_of(PSVParams(), states, statuses, plans) is None
    with pytest.raises(ValueError, match="no certified plan .*psv.warm_start_library"):
        warm_starts_of(PSVParams(warm_start_library=2), states, statuses,
                       [None, plans[1], None, None])


def test_library_plan_keeps_only_a_certificate_on_the_default_mesh(monkeypatch) -> None:
    """What a library keeps of a cold outcome: a certificate on the default mesh; not an
    unstable plan, nor a plan on a refined mesh."""
    settings = PSVParams()
    default = {"q1": np.zeros((5, settings.intervals_per_step + 1))}
    refined = {"q1": np.zeros((5, 25))}

    def keeps(status: str, solution: dict | None) -> bool:
        outcome = PSVOutcome(status=status, reason="", plan=NO_PLAN, solver_status="",
                             iterations=1, attempts=1, certificate_attempt=None,
                             wall_time_s=0.0, solution=solution)
        monkeypatch.setattr(search, "label_state", lambda *args, **kwargs: outcome)
        monkeypatch.setattr(search.PSVProblem, "pack", lambda self, values: np.ones(3),
                            raising=False)
        return search.library_plan(settings, np.zeros(10))[1] is not None

    assert keeps("stable", default) and not keeps("unstable", default)
    assert not keeps("stable", refined) and not keeps("failed", None)


@pytest.fixture(scope="module")
def library() -> PlanLibrary:
    return build_library(PSVParams(warm_start_library=1), VIABLE[None, :])


def test_a_warm_start_certifies_a_neighbour_in_fewer_iterations(library: PlanLibrary) -> None:
    """The real solver from the library's plan: the neighbour's certificate comes from the
    first start, checked from the plan alone, in fewer IPOPT iterations than the cold
    search needs."""
    problem = cached_problem(PSVParams())
    assert len(library.states) == 1
    assert library.plans.shape == (1, problem.n_w)
    cold = solve_psv(problem, NEIGHBOUR)
    warm = solve_psv(problem, NEIGHBOUR, library=library)
    assert cold.status == warm.status == "stable"
    assert warm.certificate_attempt == 1
    assert warm.iterations < cold.iterations
    plan = problem.pack(warm.solution)
    assert check_plan(problem, NEIGHBOUR, plan).is_certificate(problem.settings)


def test_explicit_starts_ignore_the_library(library: PlanLibrary) -> None:
    problem = cached_problem(PSVParams())
    guesses = [problem.pack(solve_psv(problem, VIABLE).solution)]
    with_library = solve_psv(problem, NEIGHBOUR, guesses=guesses, library=library)
    without = solve_psv(problem, NEIGHBOUR, guesses=guesses)
    assert with_library.iterations == without.iterations


def test_labelling_with_a_library_needs_its_file_and_fingerprints_its_content(
        tmp_path) -> None:
    params = Params.model_validate(tiny_params({"psv": {"warm_start_library": 2}}))
    pool, _ = build_pool(params.dataset.grid, params.dataset.filters, params.psv, build_model())
    with pytest.raises(ValueError, match="psv.warm_start_library"):
        label_pool(pool, pool["condition_id"].to_numpy()[:1], params.psv, params.dataset.grid,
                   params.compute, tmp_path / "shards", tmp_path / "l.parquet",
                   tmp_path / "t.parquet")
    grid = params.dataset.grid
    fingerprints = {label_fingerprint(params.psv, grid, "sx", digest)
                    for digest in (None, "a" * 64, "b" * 64)}
    assert len(fingerprints) == 3


def test_the_library_run_on_dask_and_a_label_run_that_uses_it(tmp_path, monkeypatch) -> None:
    """Build a tiny library on a real LocalCluster (every outcome kept, plans only for the
    certificates on the default mesh; a task
    that keeps raising stops the stage, and the rerun fills it in),
    read it back as the workers do, and label two conditions with it."""
    params = Params.model_validate(tiny_params({"psv": {"warm_start_library": 4}}))
    pool, _ = build_pool(params.dataset.grid, params.dataset.filters, params.psv, build_model())
    compute = ComputeParams(n_workers=2, shard_size=1, retries=0)
    ids = library_subset(pool, 4, params.dataset.seed)
    path = tmp_path / "library.parquet"
    monkeypatch.setenv(FAULTS_ENV, f"always={ids[1]}")
    monkeypatch.setenv(FAULT_DIR_ENV, str(tmp_path / "faults"))
    (tmp_path / "faults").mkdir()
    with pytest.raises(RuntimeError, match="library tasks kept raising"):
        build_plan_library(pool, ids, params.psv, params.dataset.grid, compute,
                           tmp_path / "library" / "shards", path, progress=False)
    assert not path.exists()
    monkeypatch.delenv(FAULTS_ENV)
    build_plan_library(pool, ids, params.psv, params.dataset.grid, compute,
                       tmp_path / "library" / "shards", path, progress=False)
    table = pq.read_table(path)
    assert table["condition_id"].to_pylist() == ids.tolist()
    report = library_report(path)
    n_w = cached_problem(params.psv.model_copy(update={"warm_start_library": None})).n_w
    plans = [p for p in table["plan"].to_pylist() if p is not None]
    assert report["n_drawn"] == 4 and report["n_plans"] >= 1
    assert report["n_plans"] == len(plans)
    assert all(len(p) == n_w for p in plans)
    assert report["counts"]["stable"] >= report["n_plans"]
    loaded = library_for(params.psv, path)
    assert len(loaded.states) == report["n_plans"]

    # two conditions outside the library, labelled by the workers with it
    others = np.setdiff1d(pool["condition_id"].to_numpy(), ids)[:2]
    shards = tmp_path / "labels" / "shards"

    def label() -> tuple[pa.Table, int]:
        run = label_pool(pool, others, params.psv, params.dataset.grid, compute, shards,
                         tmp_path / "labels.parquet", tmp_path / "timing.parquet",
                         progress=False, library_path=path)
        return pq.read_table(run.labels_path), run.summary.n_computed

    rows, computed = label()
    assert computed == 2
    states = pool_states(pool.take(pc.index_in(rows["condition_id"], pool["condition_id"])))
    warm = [label_state(params.psv, s1, library=loaded) for s1 in states]
    cold = [label_state(params.psv, s1) for s1 in states]
    assert rows["iterations"].to_pylist() == [o.iterations for o in warm]
    assert rows["iterations"].to_pylist() != [o.iterations for o in cold]
    assert label()[1] == 0  # resumed from the shards
    # another library is another search: the shards are discarded, every row recomputed
    rows_of_library = table.to_pylist()
    changed = next(row for row in rows_of_library if row["plan"] is not None)
    changed["plan"][0] += 1e-3
    write_table(pa.Table.from_pylist(rows_of_library, LIBRARY_SCHEMA), path, LIBRARY_SCHEMA)
    assert label()[1] == 2


def test_the_warm_start_limit_stops_the_library_start_and_the_next_start_follows(
        library: PlanLibrary) -> None:
    """The real solver with ``warm_start_max_iter`` 10: the library's start stops at 10
    iterations (it certifies in more from this neighbour), and the cold second start then
    certifies exactly as it does alone."""
    settings = PSVParams(warm_start_library=1)
    free = label_state(settings, NEIGHBOUR, library=library)
    assert free.certificate_attempt == 1 and free.iterations > 10
    capped = label_state(settings.model_copy(update={"warm_start_max_iter": 10}), NEIGHBOUR,
                         library=library)
    problem = cached_problem(PSVParams())
    second_alone = solve_psv(problem, NEIGHBOUR, guesses=initial_guesses(problem,
                                                                         NEIGHBOUR)[1:2])
    assert capped.status == "stable" and capped.certificate_attempt == 2
    assert capped.iterations == 10 + second_alone.iterations
