"""The dataset library without the solver: grid and filters, stratified round-robin
selection, balancing, deterministic parquet writing."""

from __future__ import annotations

import hashlib
from pathlib import Path

import casadi as ca
import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from step_viability.dataset.filters import FilterParams, com_states, filter_masks
from step_viability.dataset.grid import GridParams, initial_conditions
from step_viability.dataset.pool import build_pool
from step_viability.dataset.sampling import stratified_round_robin
from step_viability.dataset.schema import CAPTURE_RATIO_COLUMN, INITIAL_STATE_COLUMNS, POOL_SCHEMA
from step_viability.dataset.selection import CoverageGrid, balanced_selection, label_subset
from step_viability.psv.params import PSVParams
from step_viability.robot.model import N_Q, build_model
from step_viability.workspace import write_batches, write_table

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
    assert report["filter_order"] == ["com_height", "com_vertical_velocity", "capturability"]
    assert report["n_grid_states"] >= after["com_height"] >= after["com_vertical_velocity"]
    assert after["com_vertical_velocity"] >= after["capturability"] == report["pool_size"]
    assert report["pool_size"] == len(table) == int(np.logical_and.reduce(
        list(masks.values())).sum())
    assert table.schema.equals(POOL_SCHEMA)
    assert np.all(np.diff(table["condition_id"].to_numpy()) > 0)
    assert np.all(table[CAPTURE_RATIO_COLUMN].to_numpy() <= 1.0)
    assert np.all(table["S1_dCoM_y"].to_numpy() > -0.6)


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
    assert len(uniform) == 30 and np.all(np.diff(uniform) > 0)
    assert np.isin(uniform, table["condition_id"].to_numpy()).all()
    assert np.array_equal(uniform, label_subset(table, 30, "uniform", "S1_dCoM_y", (-0.6, -0.2),
                                                2, coverage, seed=0))
    assert not np.array_equal(uniform, label_subset(table, 30, "uniform", "S1_dCoM_y",
                                                    (-0.6, -0.2), 2, coverage, seed=1))
    more = label_subset(table, 45, "uniform", "S1_dCoM_y", (-0.6, -0.2), 2, coverage, seed=0)
    assert len(more) == 45 and np.isin(uniform, more).all()  # nested: shards are reused
    everything = label_subset(table, None, "border", "S1_dCoM_y", (-0.6, -0.2), 2, coverage, seed=0)
    assert np.array_equal(everything, table["condition_id"].to_numpy())


def _labels(labels: list[int | None]) -> pa.Table:
    n = len(labels)
    rng = np.random.default_rng(0)
    columns = {"condition_id": np.arange(n) * 3,
               "status": ["failed" if v is None else ("stable" if v else "unstable")
                          for v in labels],
               "label": pa.array(labels, pa.int8())}
    columns |= {name: rng.uniform(-1, 0, n) for name in INITIAL_STATE_COLUMNS}
    return pa.table(columns)


def test_balance_excludes_failed_rows_and_caps_by_the_minority() -> None:
    labels = _labels([1] * 12 + [0] * 4 + [None] * 3)
    coverage = CoverageGrid.of_pool(labels, bins=2)
    selection = balanced_selection(labels, 10, coverage, seed=0)
    assert (selection.n_per_class, selection.short) == (4, True)
    assert selection.available == {"stable": 12, "unstable": 4}
    chosen = set(selection.condition_ids.tolist())
    failed = set(labels["condition_id"].to_numpy()[16:].tolist())
    assert not chosen & failed
    label_of = dict(zip(labels["condition_id"].to_pylist(), labels["label"].to_pylist(),
                        strict=True))
    assert sorted(label_of[i] for i in chosen) == [0] * 4 + [1] * 4
    enough = balanced_selection(labels, 3, coverage, seed=0)
    assert (enough.n_per_class, enough.short, len(enough.condition_ids)) == (3, False, 6)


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
