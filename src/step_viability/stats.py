"""Small statistics shared by the reports and the benchmarks."""

from __future__ import annotations

from scipy.stats import beta


def clopper_pearson(successes: int, trials: int, level: float = 0.95) -> list[float | None]:
    """Exact (Clopper–Pearson) binomial confidence interval of ``successes`` in ``trials``:
    [B(α/2; k, n − k + 1), B(1 − α/2; k + 1, n − k)] with B the beta quantile, α = 1 − level,
    and the ends 0 and 1 when k = 0 or k = n; [None, None] when there are no trials."""
    if trials == 0:
        return [None, None]
    alpha = 1 - level
    low = 0.0 if successes == 0 else float(beta.ppf(alpha / 2, successes,
                                                    trials - successes + 1))
    high = 1.0 if successes == trials else float(beta.ppf(1 - alpha / 2, successes + 1,
                                                          trials - successes))
    return [low, high]
