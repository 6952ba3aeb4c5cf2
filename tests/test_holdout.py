"""The held-out set of continuous states (docs/holdout.md): the continuous sampler meets the
relations, the physical conditions, the filters and the grid's hull, is seeded and nested;
no held-out state is a grid state. Seconds: a small grid, no PSV solve (the labelled stage
runs in tests/test_dataset_pipeline.py, the scoring in tests/test_offgrid.py)."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from step_viability.dataset.filters import FILTER_NAMES, FilterParams, com_states, filter_masks
from step_viability.dataset.grid import GridParams, initial_conditions
from step_viability.dataset.holdout import (
    StateHull,
    lattice_offsets,
    sample_holdout_states,
    shared_states,
)
from step_viability.dataset.pool import build_pool, pool_states
from step_viability.psv.params import PSVParams
from step_viability.robot.model import build_model

GRID = GridParams(max_speed=6.0)      # speeds −3 and −6: 2^5 speed vectors per posture
FILTERS = FilterParams()
PSV = PSVParams()
N = 40


@pytest.fixture(scope="module")
def model():
    return build_model()


@pytest.fixture(scope="module")
def draw(model):
    return sample_holdout_states(N, GRID, FILTERS, PSV, model, seed=0)


# --- the continuous sampler ----------------------------------------------------------------


def test_the_hull_is_the_range_of_the_grid_states(model) -> None:
    states = initial_conditions(GRID, model)
    hull = StateHull.of_grid(GRID, model)
    np.testing.assert_allclose(hull.lows, states.min(axis=0), atol=1e-12)
    np.testing.assert_allclose(hull.highs, states.max(axis=0), atol=1e-12)
    assert hull.lows[5:].tolist() == [-6.0] * 5 and hull.highs[5:].tolist() == [-3.0] * 5


def test_held_out_states_meet_the_relations_of_section_2_3(model, draw) -> None:
    """Checked from the geometry, not with the sampler's own masks."""
    s = draw.states
    assert s.shape == (N, 10)
    q1, q2, q3, q4, q5 = s[:, :5].T
    l = model.params.l
    assert np.all((q1 > -np.pi / 2) & (q1 <= 0))
    assert np.all((q2 - q1 > 0) & (q2 - q1 <= np.pi))          # stance knee flexion
    assert np.all((q3 > -np.pi / 2) & (q3 <= 0))                # trunk not bent backward
    hip = l[0] * np.cos(q1) + l[1] * np.cos(q2)
    assert np.all((q4 > -np.arccos(np.minimum(hip / (l[3] + l[4]), 1))) & (q4 <= q2))
    assert np.all(s[:, 5:] < 0)                                 # forward motion
    points = np.stack([np.asarray(model.points(q)) for q in s[:, :5]])   # (n, 2, 6)
    np.testing.assert_allclose(points[:, 1, -1], 0.0, atol=1e-12)        # closure: foot down
    assert np.all(q5 < 0)                                       # the foot behind its knee


def test_held_out_states_meet_the_physical_conditions_and_every_filter(model, draw) -> None:
    s = draw.states
    points = np.stack([np.asarray(model.points(q)) for q in s[:, :5]])
    assert np.all(points[:, 0, -1] < 0)                         # swing foot behind
    assert np.all(s[:, 3] - s[:, 4] >= 0)                       # no swing-knee hyperextension
    lift = [float(np.asarray(model.swing_foot(q, dq)).ravel()[3])
            for q, dq in zip(s[:, :5], s[:, 5:], strict=True)]
    assert min(lift) > 0                                        # the swing foot lifts off
    masks = filter_masks(model, s, FILTERS, PSV)
    assert list(masks) == list(FILTER_NAMES)
    assert all(mask.all() for mask in masks.values())
    com = np.stack([np.asarray(model.com(ca.DM(q), ca.DM(dq))).ravel()
                    for q, dq in zip(s[:, :5], s[:, 5:], strict=True)])
    np.testing.assert_allclose(com_states(model, s), com, atol=1e-12)
    assert np.all(com[:, 1] > PSV.min_com_height)


def test_held_out_states_stay_in_the_hull_and_lie_between_grid_points(model, draw) -> None:
    hull = StateHull.of_grid(GRID, model)
    assert hull.contains(draw.states).all()
    assert np.all((draw.states[:, 5:] >= -GRID.max_speed) & (draw.states[:, 5:] <= -3.0))
    offsets = lattice_offsets(draw.states, GRID)
    assert offsets.min() > 1e-6          # off the lattice in all nine free coordinates


def test_the_draw_is_seeded_and_a_shorter_one_is_its_prefix(model, draw) -> None:
    shorter = sample_holdout_states(N // 2, GRID, FILTERS, PSV, model, seed=0)
    np.testing.assert_array_equal(shorter.states, draw.states[:N // 2])
    other = sample_holdout_states(N // 2, GRID, FILTERS, PSV, model, seed=1)
    assert not np.allclose(other.states, shorter.states)
    counts = list(draw.n_after.values())
    assert counts == sorted(counts, reverse=True) and counts[-1] >= N   # filters in turn


def test_no_held_out_state_is_a_grid_state_of_the_pool(model, draw) -> None:
    """Every training table (labels, library, balanced steps, features by their ids) is
    made of pool rows, so none can hold a held-out state if the pool holds none: checked on
    the states, and the check finds a pool state planted among them."""
    pool, _ = build_pool(GRID, FILTERS, PSV, model)
    states = pool_states(pool)
    assert not shared_states(draw.states, states).any()
    planted = np.vstack([draw.states, states[17], states[17] + 1e-12])
    found = shared_states(planted, states)
    assert found.tolist() == [False] * N + [True, True]
    assert not shared_states(states[17:18] + 1e-6, states).any()
