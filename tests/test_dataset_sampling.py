"""The dataset library without the solver: grid and filters, stratified round-robin
selection, balancing, deterministic parquet writing."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path

import casadi as ca
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from step_viability.config import load_params
from step_viability.dataset.filters import com_states, filter_masks, outside_domain
from step_viability.dataset.grid import GridParams, closure_q5, initial_conditions
from step_viability.dataset.label_run import label_report
from step_viability.dataset.params import BalanceParams, FilterParams
from step_viability.dataset.pool import build_pool
from step_viability.dataset.sampling import stratified_round_robin
from step_viability.dataset.schema import CAPTURE_RATIO_COLUMN, INITIAL_STATE_COLUMNS, POOL_SCHEMA
from step_viability.dataset.selection import (
    CoverageGrid,
    balanced_selection,
    label_budget_size,
    label_sample_size,
    label_subset,
)
from step_viability.dataset.steps import domain_check
from step_viability.psv.params import PSVParams
from step_viability.robot.model import N_Q, build_model
from step_viability.robot.parameters import RABBIT
from step_viability.stats import clopper_pearson, inverse_sampling_interval
from step_viability.workspace import write_batches, write_table

BALANCED = BalanceParams().unstable_causes  # step2 and capture_point

SMALL_GRID = GridParams(max_speed=6.0)


@pytest.fixture(scope="module")
def small_pool() -> tuple[pa.Table, dict]:
    return build_pool(SMALL_GRID, FilterParams(), PSVParams(), build_model())


def test_vectorised_com_matches_the_casadi_function() -> None:
    model = build_model()
    states = initial_conditions(SMALL_GRID, model)
    rows = np.random.default_rng(0).choice(len(states), 500, replace=False)
    # Shuffled rows: postures no longer come in runs, the result must not change.
    direct = np.asarray(model.com.map(len(rows))(ca.DM(states[rows, :N_Q].T),
                                                 ca.DM(states[rows, N_Q:].T))).T
    np.testing.assert_allclose(com_states(model, states[rows]), direct, atol=1e-12)
    np.testing.assert_allclose(com_states(model, states)[rows], direct, atol=1e-12)


def test_pool_counts_follow_the_filters(small_pool: tuple[pa.Table, dict]) -> None:
    table, report = small_pool
    model = build_model()
    masks = filter_masks(model, initial_conditions(SMALL_GRID, model), FilterParams(),
                         PSVParams())
    after = report["n_after_filter"]
    assert report["filter_order"] == ["com_height", "com_vertical_velocity", "capturability",
                                      "psv_domain"]
    assert report["n_grid_states"] >= after["com_height"] >= after["com_vertical_velocity"]
    assert after["com_vertical_velocity"] >= after["capturability"] >= after["psv_domain"]
    assert after["psv_domain"] == report["pool_size"]
    assert report["pool_size"] == len(table) == int(np.logical_and.reduce(
        list(masks.values())).sum())
    assert table.schema.equals(POOL_SCHEMA)
    assert np.all(np.diff(table["condition_id"].to_numpy()) > 0)
    assert np.all(table[CAPTURE_RATIO_COLUMN].to_numpy() <= 1.0)
    assert np.all(table["S1_dCoM_y"].to_numpy() > -0.6)


def test_a_state_outside_the_psv_domain_at_t0_is_filtered_out_not_labelled(
        small_pool: tuple[pa.Table, dict]) -> None:
    """The domain filter names the posture bound S1 violates; the pool (what the label
    stage draws from) holds no such state, and it removes states the other three keep."""
    table, report = small_pool
    model, psv = build_model(), PSVParams()
    lean = [0.0, 0.314, 0.942, 0.0, closure_q5(0.0, 0.314, 0.0, RABBIT.l), *[-3.0] * 5]
    bent = [0.314, 0.0, 0.0, 0.0, closure_q5(0.314, 0.0, 0.0, RABBIT.l), *[-3.0] * 5]
    upright = [0.0, 0.314, 0.0, 0.0, closure_q5(0.0, 0.314, 0.0, RABBIT.l), *[-3.0] * 5]
    verdict = outside_domain(model, np.array([lean, bent, upright]), psv)
    assert verdict.tolist() == ["trunk_angle", "stance_knee", ""]
    q3 = table["S1_Q3"].to_numpy()
    assert np.all((q3 >= psv.trunk_range[0]) & (q3 <= psv.trunk_range[1]))
    assert report["n_after_filter"]["capturability"] > report["n_after_filter"]["psv_domain"]
    # the balance report checks the selected steps again, on their own initial states
    steps = pa.table({c: [lean[i], bent[i], upright[i], upright[i]]
                      for i, c in enumerate(INITIAL_STATE_COLUMNS)})
    assert domain_check(model, steps, psv) == {"n": 2, "by_bound": {"stance_knee": 1,
                                                                    "trunk_angle": 1}}
    assert domain_check(model, table.slice(0, 50), psv) == {"n": 0, "by_bound": {}}


def test_round_robin_gives_equal_shares_capped_by_small_strata() -> None:
    keys = np.repeat([0, 1, 2, 3], [50, 3, 50, 20])
    picked = stratified_round_robin([keys], 40, seed=1)
    counts = np.bincount(keys[picked], minlength=4)
    assert counts[1] == 3 and sorted(counts.tolist()) == [3, 12, 12, 13]
    assert len(np.unique(picked)) == 40
    # The shares do not depend on the row order; a seed fixes the set.
    order = np.random.default_rng(5).permutation(len(keys))
    again = np.sort(order[stratified_round_robin([keys[order]], 40, seed=1)])
    assert counts.tolist() == np.bincount(keys[again], minlength=4).tolist()
    assert not np.array_equal(picked, stratified_round_robin([keys], 40, seed=2))
    assert np.array_equal(picked, stratified_round_robin([keys], 40, seed=1))
    assert len(stratified_round_robin([keys], 10_000, seed=1)) == len(keys)


def test_nested_strata_share_the_outer_level_first() -> None:
    outer = np.repeat([0, 1], [90, 10])
    inner = np.arange(100) % 7
    picked = stratified_round_robin([outer, inner], 20, seed=0)
    assert np.bincount(outer[picked]).tolist() == [10, 10]
    assert len(np.unique(inner[picked[outer[picked] == 0]])) == 7


def test_label_subset_stays_in_the_band_and_is_seeded(small_pool: tuple[pa.Table, dict]) -> None:
    table, _ = small_pool
    coverage = CoverageGrid.of_pool(table, bins=2)
    ids = label_subset(table, 30, "border", "S1_dCoM_y", (-0.6, -0.2), 2, coverage, seed=0)
    chosen = table.filter(pa.compute.is_in(table["condition_id"], pa.array(ids)))
    vy = chosen["S1_dCoM_y"].to_numpy()
    assert len(ids) == 30 and np.all((vy >= -0.6) & (vy <= -0.2))
    assert int((vy < -0.4).sum()) == 15  # equal shares over the two bins
    assert np.array_equal(ids, label_subset(table, 30, "border", "S1_dCoM_y", (-0.6, -0.2), 2,
                                            coverage, seed=0))
    uniform = label_subset(table, 30, "uniform", "S1_dCoM_y", (-0.6, -0.2), 2, coverage, seed=0)
    drawn = np.random.default_rng(0).permutation(table.num_rows)[:30]
    assert np.array_equal(uniform, table["condition_id"].to_numpy()[drawn])  # in draw order
    assert np.isin(uniform, table["condition_id"].to_numpy()).all()
    assert np.array_equal(uniform, label_subset(table, 30, "uniform", "S1_dCoM_y", (-0.6, -0.2),
                                                2, coverage, seed=0))
    assert not np.array_equal(uniform, label_subset(table, 30, "uniform", "S1_dCoM_y",
                                                    (-0.6, -0.2), 2, coverage, seed=1))
    more = label_subset(table, 45, "uniform", "S1_dCoM_y", (-0.6, -0.2), 2, coverage, seed=0)
    assert len(more) == 45 and np.isin(uniform, more).all()  # nested: shards are reused
    everything = label_subset(table, None, "border", "S1_dCoM_y", (-0.6, -0.2), 2, coverage, seed=0)
    assert np.array_equal(everything, table["condition_id"].to_numpy())


def _labels(labels: list[int | None], causes: list[str] | None = None) -> pa.Table:
    """Label rows; an unstable row's cause is ``causes``' (in order), step2 by default."""
    n = len(labels)
    rng = np.random.default_rng(0)
    unstable_causes = iter(causes or [])
    columns = {"condition_id": np.arange(n) * 3,
               "status": ["failed" if v is None else ("stable" if v else "unstable")
                          for v in labels],
               "label": pa.array(labels, pa.int8()),
               "cause": [next(unstable_causes, "step2") if v == 0 else None for v in labels]}
    columns |= {name: rng.uniform(-1, 0, n) for name in INITIAL_STATE_COLUMNS}
    return pa.table(columns)


def test_balance_excludes_failed_rows_and_caps_by_the_minority() -> None:
    labels = _labels([1] * 12 + [0] * 4 + [None] * 3)
    coverage = CoverageGrid.of_pool(labels, bins=2)
    selection = balanced_selection(labels, 10, coverage, seed=0, unstable_causes=BALANCED)
    assert (selection.n_per_class, selection.short) == (4, True)
    assert selection.available == {"stable": 12, "unstable": 4}
    chosen = set(selection.condition_ids.tolist())
    failed = set(labels["condition_id"].to_numpy()[16:].tolist())
    assert not chosen & failed
    label_of = dict(zip(labels["condition_id"].to_pylist(), labels["label"].to_pylist(),
                        strict=True))
    assert sorted(label_of[i] for i in chosen) == [0] * 4 + [1] * 4
    enough = balanced_selection(labels, 3, coverage, seed=0, unstable_causes=BALANCED)
    assert (enough.n_per_class, enough.short, len(enough.condition_ids)) == (3, False, 6)


def test_the_default_balanced_set_holds_no_step1_label_and_counts_them() -> None:
    causes = ["step1", "step2", "step1", "capture_point", "step1", "step2"]
    labels = _labels([1] * 8 + [0] * 6, causes)
    coverage = CoverageGrid.of_pool(labels, bins=2)
    selection = balanced_selection(labels, 8, coverage, seed=0, unstable_causes=BALANCED)
    assert selection.available == {"stable": 8, "unstable": 3}
    assert selection.left_out == {"step1": 3} and selection.n_per_class == 3
    cause_of = dict(zip(labels["condition_id"].to_pylist(), labels["cause"].to_pylist(),
                        strict=True))
    chosen = [cause_of[i] for i in selection.condition_ids.tolist()]
    assert "step1" not in chosen and sorted(c for c in chosen if c) == [
        "capture_point", "step2", "step2"]
    everything = balanced_selection(labels, 8, coverage, seed=0,
                                    unstable_causes=("step1", "step2", "capture_point"))
    assert (everything.n_per_class, everything.left_out) == (6, {})
    only_falls = _labels([1] * 4 + [0] * 3, ["step1"] * 3)
    with pytest.raises(ValueError, match="no unstable rows .*step1': 3.*n_label"):
        balanced_selection(only_falls, 4, CoverageGrid.of_pool(only_falls, bins=2), seed=0,
                           unstable_causes=BALANCED)


def test_written_bytes_do_not_depend_on_how_rows_are_split(tmp_path: Path) -> None:
    table = pa.table({"condition_id": np.arange(2500), "x": np.sin(np.arange(2500.0)),
                      "series": [[float(i)] * (i % 5) for i in range(2500)]})
    write_table(table, tmp_path / "whole.parquet")
    pieces = [table.slice(0, 7), table.slice(7, 1500), table.slice(1507)]
    write_batches(pieces, table.schema, tmp_path / "pieces.parquet")
    digest = {name: hashlib.sha256((tmp_path / name).read_bytes()).hexdigest()
              for name in ("whole.parquet", "pieces.parquet")}
    assert digest["whole.parquet"] == digest["pieces.parquet"]
    assert pq.read_table(tmp_path / "pieces.parquet").equals(table)
    assert pq.ParquetFile(tmp_path / "whole.parquet").metadata.num_row_groups == 3


def _synthetic_labels(pool: pa.Table, ids: np.ndarray, path: Path) -> float:
    """Write labels for the pool rows ``ids`` (stable iff the initial CoM vertical velocity
    is above the pool's 30% quantile, one row in 50 failed) and return the pool's stable
    fraction under that rule."""
    vy = pool["S1_dCoM_y"].to_numpy()
    stable = vy > np.quantile(vy, 0.3)
    row_of = {int(i): k for k, i in enumerate(pool["condition_id"].to_numpy())}
    rows = np.array([row_of[int(i)] for i in ids])
    status = np.where(stable[rows], "stable", "unstable").astype(object)
    status[::50] = "failed"
    write_table(pa.table({
        "condition_id": pa.array(ids, pa.int64()), "status": status.tolist(),
        "label": pa.array([None if s == "failed" else int(s == "stable") for s in status],
                          pa.int8()),
        "cause": [("step2" if k % 2 else "step1") if s == "unstable" else None
                  for k, s in enumerate(status)],
        "error": [None] * len(ids), "reason": [None] * len(ids),
        **{name: pool[name].take(rows) for name in INITIAL_STATE_COLUMNS}}), path)
    return float(stable.mean())


def test_a_uniform_sample_estimates_the_pool_stable_fraction_and_a_border_one_does_not(
        small_pool: tuple[pa.Table, dict], tmp_path: Path) -> None:
    table, _ = small_pool
    coverage = CoverageGrid.of_pool(table, bins=2)
    covered = {"uniform": 0, "border": 0}
    for seed in range(20):
        for method in covered:
            ids = label_subset(table, 300, method, "S1_dCoM_y", (-0.6, -0.2), 2, coverage, seed)
            path = tmp_path / f"{method}-{seed}.parquet"
            truth = _synthetic_labels(table, ids, path)
            report = label_report(path, table, method, "S1_dCoM_y", (-0.6, -0.2), 2)
            counts = report["counts"]
            assert counts["failed"] == 6 and sum(counts.values()) == 300
            assert (report["sampling"], report["n_pool"]) == (method, table.num_rows)
            assert report["stable_fraction"] == counts["stable"] / 294
            assert report["stable_fraction_ci95"] == clopper_pearson(counts["stable"], 294)
            low, high = report["stable_fraction_ci95"]
            covered[method] += int(low <= truth <= high)
    assert covered["uniform"] >= 17  # a 95% interval: 19 of 20 expected
    assert covered["border"] <= 3    # the border band is mostly unstable: not an estimate


def test_a_sequentially_stopped_uniform_sample_reports_the_inverse_sampling_interval(
        small_pool: tuple[pa.Table, dict], tmp_path: Path) -> None:
    """Labels in the order of the uniform draw, stopped at the row where both classes reach
    40: the minority (unstable) stopped it, the interval is the inverse-sampling one mapped
    to the stable fraction, and it holds the pool's fraction in about 19 of 20 draws."""
    table, _ = small_pool
    coverage = CoverageGrid.of_pool(table, bins=2)
    covered = 0
    for seed in range(20):
        order = label_subset(table, 1000, "uniform", "S1_dCoM_y", (-0.6, -0.2), 2, coverage,
                             seed)
        truth = _synthetic_labels(table, order, tmp_path / "drawn.parquet")
        drawn = pq.read_table(tmp_path / "drawn.parquet")
        status = drawn["status"].to_pylist()
        stop = next(k for k in range(len(status))
                    if min(status[:k + 1].count("stable"), status[:k + 1].count("unstable")) >= 40)
        write_table(drawn.slice(0, stop + 1), tmp_path / "stopped.parquet")
        report = label_report(tmp_path / "stopped.parquet", table, "uniform", "S1_dCoM_y",
                              (-0.6, -0.2), 2, stopping_class=status[stop])
        counts = report["counts"]
        decided = counts["stable"] + counts["unstable"]
        assert (status[stop], counts["unstable"], report["stopping_class"]) == (
            "unstable", 40, "unstable")
        low, high = inverse_sampling_interval(40, decided)
        assert report["stable_fraction_ci95"] == [1 - high, 1 - low]
        assert report["stable_fraction_ci95"] != clopper_pearson(counts["stable"], decided)
        covered += int(1 - high <= truth <= 1 - low)
    assert covered >= 17


def test_balance_from_a_uniform_sample_spreads_each_class_evenly_over_the_cells(
        small_pool: tuple[pa.Table, dict], tmp_path: Path) -> None:
    table, _ = small_pool
    coverage = CoverageGrid.of_pool(table, bins=2)
    ids = label_subset(table, 2000, "uniform", "S1_dCoM_y", (-0.6, -0.2), 2, coverage, seed=3)
    _synthetic_labels(table, ids, tmp_path / "labels.parquet")
    labels = pq.read_table(tmp_path / "labels.parquet")
    selection = balanced_selection(labels, 200, coverage, seed=0,
                                   unstable_causes=("step1", "step2", "capture_point"))
    assert (selection.n_per_class, selection.short) == (200, False)
    chosen = np.isin(labels["condition_id"].to_numpy(), selection.condition_ids)
    cells, label = coverage.cells(labels), labels["label"].to_numpy(zero_copy_only=False)
    for value in (0, 1):
        in_class = label == value
        keys = np.unique(cells[in_class])
        available = np.array([(in_class & (cells == k)).sum() for k in keys])
        taken = np.array([(chosen & in_class & (cells == k)).sum() for k in keys])
        assert taken.sum() == 200 and len(keys) > 10
        # water-filling: a cell with rows left never has two fewer than another cell
        open_cells = taken < available
        assert taken[open_cells].min() >= taken.max() - 1


# The paper profile's label stage gets 1 h 30 min of the 1 h 45 min that the library and the
# label stage share (the library's 200 cold states take about 10 min on 2 workers).
PAPER_LABEL_BUDGET_S = 5400.0


def test_the_paper_cap_is_what_its_budget_buys_from_the_quick_profile_labels() -> None:
    """The quick labels are a sequential sample stopped by its short class (stable against
    the unstable rows of the balanced causes) inside its cap. The paper profile's cap is the
    smaller of the sample that could give n_per_class per class (``label_sample_size``, the
    unstable rows of other causes counted as decided but taken by neither class) and the
    labels its time budget buys at the quick labels' mean solver time
    (``label_budget_size``)."""
    root = Path(__file__).resolve().parents[1]
    params = load_params(root / "params.yaml")
    report = json.loads((root / "reports" / "dataset" / "labels.json").read_text())
    solver = json.loads((root / "reports" / "dataset" / "solver_time.json").read_text())
    quick, paper = params.profiles["quick"], params.profiles["paper"]
    assert params.dataset.label_sampling.stop_at_n_per_class
    assert report["n_labelled"] == sum(report["counts"].values()) <= quick.n_label
    balanced = sum(c["n"] for c in report["causes"].values() if c["balanced"])
    counts = {"stable": report["counts"]["stable"], "unstable": balanced,
              "failed": report["counts"]["failed"],
              "not_balanced": report["counts"]["unstable"] - balanced}
    assert paper.n_label == min(label_sample_size(paper.n_per_class, counts),
                                label_budget_size(PAPER_LABEL_BUDGET_S,
                                                  params.compute.n_workers, solver["mean_s"]))


def test_label_sample_size_leaves_the_minority_class_enough_rows() -> None:
    counts = {"stable": 780, "unstable": 200, "failed": 20}
    n = label_sample_size(1000, counts, margin=1.0, round_to=1)
    q_low = clopper_pearson(200, 980)[0]
    f_high = clopper_pearson(20, 1000)[1]
    assert n * q_low * (1 - f_high) >= 1000 > (n - 1) * q_low * (1 - f_high)
    assert label_sample_size(1000, counts) % 100 == 0
    assert label_sample_size(1000, counts, margin=1.2) > label_sample_size(1000, counts)
    # the same sample with the classes swapped needs the same size: the minority decides
    swapped = {"stable": 200, "unstable": 780, "failed": 20}
    assert label_sample_size(1000, swapped) == label_sample_size(1000, counts)
    with pytest.raises(ValueError, match="both classes"):
        label_sample_size(1000, {"stable": 900, "unstable": 0, "failed": 0})
    # decided rows that neither class takes (causes left out) dilute the minority's share
    diluted = {**counts, "not_balanced": 980}
    assert label_sample_size(1000, diluted, margin=1.0, round_to=1) > 1.9 * n


def test_a_label_budget_buys_whole_hundreds_of_labels_at_the_measured_rate() -> None:
    assert label_budget_size(6300.0, 2, 3.5) == 3600
    assert label_budget_size(6300.0, 2, 3.5, round_to=1) == 3600
    assert label_budget_size(6299.0, 2, 3.5) == 3500
    assert label_budget_size(100.0, 1, 2.0, round_to=1) == 50
    with pytest.raises(ValueError, match="mean_label_s > 0"):
        label_budget_size(6300.0, 2, 0.0)
