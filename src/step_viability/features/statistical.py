"""Statistical features (paper, section 2.6.1): the distribution of a series' values.

None of them uses the order of the samples: shuffling a series leaves them unchanged. Every
function maps a batch ``x`` of shape ``(n_series, N)`` to one value per row (see ``_common``).
``m_k = (1/N) Σ_i (x_i - μ)^k`` denotes the k-th central sample moment.
"""

from __future__ import annotations

import math
from fractions import Fraction
from functools import lru_cache
from typing import Annotated, Literal

import numba
import numpy as np
from pydantic import Field

from step_viability.features._common import Batch, Values, row_deviations


def mean(x: Batch) -> Values:
    """Mean (eq. 1): ``μ = (1/N) Σ_{i=1}^{N} x_i``. Same as tsfresh ``mean``."""
    return x.mean(axis=1)


def variance(x: Batch) -> Values:
    """Variance (eq. 2), the biased estimator: ``σ² = (1/N) Σ_{i=1}^{N} (x_i - μ)²``.

    Same as tsfresh ``variance``; 0 for a constant series.
    """
    return x.var(axis=1)


def _divide_or_nan(numerator: Values, denominator: Values) -> Values:
    """``numerator / denominator``, NaN where the denominator is zero (no warning)."""
    out = np.full_like(numerator, np.nan)
    np.divide(numerator, denominator, out=out, where=denominator != 0)
    return out


@numba.njit(cache=True)
def _central_moments(x: Batch, power: int) -> tuple[Values, Values]:
    """``m₂`` and ``m_power`` of every row."""
    n = x.shape[1]
    d = np.empty(n)
    m2 = np.empty(x.shape[0])
    m_power = np.empty(x.shape[0])
    for row in range(x.shape[0]):
        row_deviations(x[row], d)
        squares = 0.0
        powers = 0.0
        for value in d:
            square = value * value
            squares += square
            powers += square * (value if power == 3 else square)
        m2[row] = squares / n
        m_power[row] = powers / n
    return m2, m_power


def skewness(x: Batch, bias_corrected: bool = False) -> Values:
    """Skewness (eq. 3): ``κ₃ = m₃ / m₂^{3/2}``.

    With ``bias_corrected`` the adjusted Fisher–Pearson coefficient
    ``G₁ = κ₃ · √(N(N-1)) / (N-2)`` (pandas' and so tsfresh's ``skewness``), defined for N >= 3.
    NaN for a constant series (``m₂ = 0``) and, with ``bias_corrected``, for N < 3.
    """
    m2, m3 = _central_moments(x, 3)
    g1 = _divide_or_nan(m3, m2**1.5)
    if not bias_corrected:
        return g1
    n = x.shape[1]
    if n < 3:
        return np.full(x.shape[0], np.nan)
    return g1 * (np.sqrt(n * (n - 1.0)) / (n - 2.0))


def kurtosis(x: Batch, excess: bool = True, bias_corrected: bool = False) -> Values:
    """Kurtosis: ``β₂ = m₄ / m₂²`` (eq. 4), minus 3 when ``excess``.

    The paper's eq. 4 is ``β₂`` (3 for a Gaussian) while its text says "κ₄ = 0 for a Gaussian":
    the default follows the text, ``κ₄ = β₂ - 3``, keeping eq. 4's moment estimator.
    With ``bias_corrected`` the adjusted coefficient
    ``G₂ = ((N+1)(β₂-3) + 6)(N-1) / ((N-2)(N-3))`` (pandas' and so tsfresh's ``kurtosis``),
    defined for N >= 4, plus 3 when not ``excess``.
    NaN for a constant series (``m₂ = 0``) and, with ``bias_corrected``, for N < 4.
    """
    m2, m4 = _central_moments(x, 4)
    beta2 = _divide_or_nan(m4, m2 * m2)
    if bias_corrected:
        n = x.shape[1]
        if n < 4:
            return np.full(x.shape[0], np.nan)
        g2 = ((n + 1.0) * (beta2 - 3.0) + 6.0) * (n - 1.0) / ((n - 2.0) * (n - 3.0))
        return g2 if excess else g2 + 3.0
    return beta2 - 3.0 if excess else beta2


def minimum(x: Batch) -> Values:
    """Minimum (eq. 5): ``min{x_1, ..., x_N}``. Same as tsfresh ``minimum``."""
    return x.min(axis=1)


def maximum(x: Batch) -> Values:
    """Maximum (eq. 6): ``max{x_1, ..., x_N}``. Same as tsfresh ``maximum``."""
    return x.max(axis=1)


@lru_cache(maxsize=1024)
def _order_statistic_position(q: float, n_samples: int) -> tuple[int, int, float]:
    """0-based positions of the order statistics below and above ``q(N-1)`` and the fraction of
    the way between them, with ``q`` taken as the decimal it is written as (0.1 is 1/10)."""
    h = Fraction(repr(q)) * (n_samples - 1)
    below = math.floor(h)
    return below, min(below + 1, n_samples - 1), float(h - below)


def quantile(
    x: Batch,
    q: Annotated[float, Field(ge=0.0, le=1.0)] = 0.1,
    method: Literal["higher", "linear"] = "higher",
) -> Values:
    """q-quantile of the values; the paper's 10 % quantile is ``q = 0.1``.

    ``higher`` is eq. 7, an order statistic: ``x'_{⌈q(N-1)+1⌉}`` with ``x'`` the values sorted
    ascending (1-based); numpy's ``method="higher"``.
    ``linear`` interpolates between the two neighbouring order statistics,
    ``x'_⌊h⌋ + (h - ⌊h⌋)(x'_{⌊h⌋+1} - x'_⌊h⌋)`` with ``h = q(N-1) + 1``: numpy's default and
    tsfresh's ``quantile``. The two agree when ``q(N-1)`` is an integer.
    """
    below, above, fraction = _order_statistic_position(q, x.shape[1])
    if fraction == 0.0:
        return np.partition(x, below, axis=1)[:, below]
    ordered = np.partition(x, [below, above], axis=1)
    if method == "higher":
        return ordered[:, above]
    return ordered[:, below] + fraction * (ordered[:, above] - ordered[:, below])
