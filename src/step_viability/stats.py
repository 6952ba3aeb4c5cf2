"""Small statistics shared by the reports and the benchmarks."""

from __future__ import annotations

import math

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


def inverse_sampling_interval(successes: int, trials: int,
                              level: float = 0.95) -> list[float | None]:
    """Exact confidence interval of a success probability q under inverse sampling: trials
    ran until the ``successes``-th success, which was trial ``trials`` (a negative binomial
    count, the case of a sequential stop at a quota). With r successes in n trials,

        P(N ≤ n | q) = P(Bin(n, q) ≥ r),    P(N ≥ n | q) = P(Bin(n − 1, q) ≤ r − 1),

    so the ends solve each tail = α/2: [B(α/2; r, n − r + 1), B(1 − α/2; r, n − r)] with B
    the beta quantile, the upper end 1 when r = n. The lower end is Clopper–Pearson's, the
    upper one at most Clopper–Pearson's (which treats n as fixed); [None, None] without
    successes."""
    if successes < 1 or trials < successes:
        return [None, None]
    alpha = 1 - level
    low = float(beta.ppf(alpha / 2, successes, trials - successes + 1))
    high = 1.0 if successes == trials else float(beta.ppf(1 - alpha / 2, successes,
                                                          trials - successes))
    return [low, high]


def wilson(k: int, n: int) -> list[float] | None:
    """The Wilson score 95% interval of a proportion k/n (None when n = 0):

        (p + z²/2n ± z·√(p(1 − p)/n + z²/4n²)) / (1 + z²/n),   z = 1.96."""
    if n == 0:
        return None
    z, p = 1.959964, k / n
    centre = (p + z * z / (2 * n)) / (1 + z * z / n)
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
    return [centre - half, centre + half]
