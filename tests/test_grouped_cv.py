"""Cross-validation that cannot read a neighbour's label, and the intervals of every
figure off the grid (docs/holdout.md): grouped folds never split a group; the neighbour
share on a hand-made lattice; the stratified bootstrap interval covers a known ROC AUC at its
level, and a replicate is the metric of the rows it draws."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.stats import norm

from step_viability.modeling.bootstrap import (
    balanced_resample,
    metrics_with_intervals,
    replicate_metrics,
)
from step_viability.modeling.cross_validation import assign_folds
from step_viability.modeling.groups import lattice_indices, neighbour_share, state_groups
from step_viability.modeling.metrics import classification_metrics
from step_viability.modeling.params import CrossValidationParams

ANGLE_STEP, SPEED_STEP = 0.3140, 3.0


# --- grouped folds and their leak ----------------------------------------------------------


def lattice_states(n: int, seed: int) -> np.ndarray:
    """``n`` distinct states on the grid's lattice (Q5 free: not a lattice coordinate)."""
    rng = np.random.default_rng(seed)
    k = np.unique(rng.integers(-4, 1, size=(4 * n, 9)), axis=0)
    k = k[rng.permutation(len(k))[:n]]
    states = np.zeros((n, 10))
    states[:, :4] = k[:, :4] * ANGLE_STEP
    states[:, 4] = rng.uniform(-2, -1, n)
    states[:, 5:] = k[:, 4:] * SPEED_STEP
    return states


def test_grouped_folds_never_split_a_group() -> None:
    states = lattice_states(300, seed=3)
    y = np.random.default_rng(4).integers(0, 2, 300)
    indices = lattice_indices(states, ANGLE_STEP, SPEED_STEP)
    for scheme in ("posture", "block"):
        groups = state_groups(indices, scheme, block_size=2)
        cv = CrossValidationParams(n_splits=5, seed=0, groups=scheme)
        folds = assign_folds(y, cv, groups)
        assert sorted(set(folds.tolist())) == [0, 1, 2, 3, 4]
        for g in np.unique(groups):
            assert len(set(folds[groups == g].tolist())) == 1, (scheme, g)
        np.testing.assert_array_equal(folds, assign_folds(y, cv, groups))   # seeded
    posture = state_groups(indices, "posture")
    same = (indices[:, None, :4] == indices[None, :, :4]).all(axis=2)
    assert np.array_equal(same, posture[:, None] == posture[None, :])


def test_groups_are_required_exactly_when_cv_groups_is_set() -> None:
    y = np.array([0, 1] * 10)
    with pytest.raises(ValueError, match="cv.groups is 'posture': pass the group"):
        assign_folds(y, CrossValidationParams(groups="posture"))
    with pytest.raises(ValueError, match="cv.groups is 'none': pass no groups"):
        assign_folds(y, CrossValidationParams(), np.arange(20))
    with pytest.raises(ValueError, match="3 groups, fewer than cv.n_splits"):
        assign_folds(y, CrossValidationParams(groups="block"), np.arange(20) % 3)


def test_neighbour_share_on_a_hand_made_lattice() -> None:
    """Seven states: a chain 0-1-2-3 along the first coordinate, 4 one step from 0 in the
    last coordinate, 5 diagonal to 0 (two coordinates: no neighbour), 6 alone."""
    k = np.zeros((7, 9), dtype=np.int64)
    k[:4, 0] = [0, 1, 2, 3]
    k[4, 8] = 1
    k[5, :2] = [1, 1]          # one step from 1 in the second coordinate, diagonal to 0
    k[6, :] = 5
    folds = np.array([0, 0, 1, 1, 1, 2, 0])
    # neighbours: 0-1, 1-2, 2-3, 0-4, 1-5; in another fold: 1-2 (0|1), 0-4 (0|1), 1-5 (0|2)
    result = neighbour_share(k, folds)
    # rows with a neighbour in another fold: 0 (4), 1 (2, 5), 2 (1), 4 (0), 5 (1)
    assert result["n_with_neighbour_in_training"] == 5
    assert result["share_with_neighbour_in_training"] == pytest.approx(5 / 7)
    # rows with a neighbour in the same fold: 0 (1), 1 (0), 2 (3), 3 (2)
    assert result["share_with_neighbour_in_same_fold"] == pytest.approx(4 / 7)
    assert result["share_with_neighbour"] == pytest.approx(6 / 7)   # all but 6
    one_fold = neighbour_share(k, np.zeros(7, dtype=int))
    assert one_fold["share_with_neighbour_in_training"] == 0.0
    with pytest.raises(ValueError, match="share one lattice point"):
        neighbour_share(np.vstack([k, k[:1]]), np.zeros(8, dtype=int))


def test_lattice_indices_round_positions_and_speeds_and_skip_q5() -> None:
    state = np.array([[-0.314, 0.628, -0.942, 0.0, -1.234, -3.0, -6.0, -9.0, -12.0, -15.0]])
    assert lattice_indices(state, 0.314, 3.0).tolist() == [[-1, 2, -3, 0, -1, -2, -3, -4, -5]]


# --- the bootstrap -------------------------------------------------------------------------


def binormal(n: int, d: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """n stable scores ~ N(d, 1), n unstable ~ N(0, 1): ROC AUC Φ(d/√2)."""
    rng = np.random.default_rng(seed)
    y = np.repeat([1, 0], n)
    return y, np.r_[rng.normal(d, 1.0, n), rng.normal(0.0, 1.0, n)]


def test_the_bootstrap_interval_covers_a_known_auc_at_its_level() -> None:
    d, n = 1.0, 150
    true_auc = norm.cdf(d / math.sqrt(2))          # 0.7602
    covered, widths = [], []
    for seed in range(60):
        y, p = binormal(n, d, seed)
        record = metrics_with_intervals(y, p, 0.5, n_boot=400, seed=seed)
        low, high = record["roc_auc_ci95"]
        assert low <= record["roc_auc"] <= high
        covered.append(low <= true_auc <= high)
        widths.append(high - low)
    # 95% nominal: 60 trials cover at least 51 times unless the level is wrong (P < 1%)
    assert 51 <= sum(covered) <= 60
    # Hanley & McNeil's standard error of the AUC: the width should be about 2·1.96·SE
    a = true_auc
    q1, q2 = a / (2 - a), 2 * a * a / (1 + a)
    se = math.sqrt((a * (1 - a) + (n - 1) * (q1 - a * a) + (n - 1) * (q2 - a * a)) / (n * n))
    assert 0.8 < np.mean(widths) / (2 * 1.96 * se) < 1.25


def test_a_bootstrap_replicate_is_the_metric_of_its_resampled_rows() -> None:
    """The weighted formula of one replicate (ties included) equals the metric computed on
    the rows the replicate draws."""
    rng = np.random.default_rng(0)
    y = rng.integers(0, 2, 60)
    p = np.round(rng.random(60), 1)              # many ties
    replicates = replicate_metrics(y, p, 0.45, n_boot=3, seed=11)
    draw = np.random.default_rng(11)
    pos, neg = np.flatnonzero(y == 1), np.flatnonzero(y == 0)
    w1 = draw.multinomial(pos.size, np.full(pos.size, 1 / pos.size), size=3)
    w0 = draw.multinomial(neg.size, np.full(neg.size, 1 / neg.size), size=3)
    for b in range(3):
        rows = np.r_[np.repeat(pos, w1[b]), np.repeat(neg, w0[b])]
        expected = classification_metrics(y[rows], p[rows], 0.45)
        for name in ("roc_auc", "balanced_accuracy", "specificity", "recall"):
            assert replicates[name][b] == pytest.approx(expected[name], abs=1e-12), name


def test_the_balanced_resample_keeps_the_smaller_class_and_draws_the_larger() -> None:
    y = np.r_[np.ones(30, dtype=int), np.zeros(12, dtype=int)]
    rows = balanced_resample(y, seed=0)
    assert np.sum(y[rows] == 1) == np.sum(y[rows] == 0) == 12
    assert set(np.flatnonzero(y == 0)) <= set(rows.tolist())
    np.testing.assert_array_equal(rows, balanced_resample(y, seed=0))
