"""Exact binomial intervals."""

from __future__ import annotations

import pytest

from step_viability.stats import clopper_pearson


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
