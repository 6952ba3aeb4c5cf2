"""Exact binomial intervals, for a fixed number of trials and for inverse sampling."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.stats import binom

from step_viability.stats import clopper_pearson, inverse_sampling_interval


@pytest.mark.parametrize(("k", "n", "low", "high"), [
    (0, 10, 0.0, 0.30850),      # (α/2)^(1/n) = 0.025^(1/10) → 1 − 0.6915
    (5, 10, 0.18709, 0.81291),  # the textbook Clopper–Pearson interval
    (10, 10, 0.69150, 1.0),
    (1, 76, 0.00033, 0.07114),  # 1 − 0.975^(1/76); (1−p)^76 + 76p(1−p)^75 = 0.025
])
def test_clopper_pearson_matches_known_intervals(k, n, low, high):
    interval = clopper_pearson(k, n)
    assert interval == pytest.approx([low, high], abs=5e-5)


def test_no_trials_no_interval():
    assert clopper_pearson(0, 0) == [None, None]


@pytest.mark.parametrize(("r", "n"), [(1, 1), (1, 7), (5, 40), (250, 1150), (4000, 19900)])
def test_inverse_sampling_ends_solve_the_negative_binomial_tails(r, n):
    """N, the trial of the r-th success: P(N <= n | low) = P(Bin(n, low) >= r) = 2.5% and
    P(N >= n | high) = P(Bin(n - 1, high) <= r - 1) = 2.5%, by the binomial's own cdf."""
    low, high = inverse_sampling_interval(r, n)
    assert binom.sf(r - 1, n, low) == pytest.approx(0.025, rel=1e-6)
    if r == n:
        assert high == 1.0
    else:
        assert binom.cdf(r - 1, n - 1, high) == pytest.approx(0.025, rel=1e-6)
    cp_low, cp_high = clopper_pearson(r, n)
    assert low == pytest.approx(cp_low) and high <= cp_high  # n is not fixed: shorter


def test_inverse_sampling_covers_the_probability_of_a_stopped_sample():
    """A sequential sample stopped at the r-th success: the interval holds q about 95% of
    the time (seeded simulation of 4000 stops)."""
    q, r = 0.2, 30
    rng = np.random.default_rng(0)
    trials = r + rng.negative_binomial(r, q, size=4000)  # failures before the r-th success
    covered = [low <= q <= high for low, high in (inverse_sampling_interval(r, int(n))
                                                  for n in trials)]
    assert 0.94 <= np.mean(covered) <= 0.965


def test_inverse_sampling_without_a_success_has_no_interval():
    assert inverse_sampling_interval(0, 5) == [None, None]
    assert inverse_sampling_interval(3, 2) == [None, None]


def test_the_wilson_interval_holds_the_proportion_and_matches_a_known_value():
    from step_viability.stats import wilson

    low, high = wilson(21, 148)
    assert 0 < low < 21 / 148 < high < 1
    assert (round(low, 4), round(high, 4)) == (0.0947, 0.2072)
    assert wilson(0, 10)[0] == 0.0 and wilson(3, 0) is None
