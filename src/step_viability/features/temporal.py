"""Temporal features (paper, section 2.6.2): how a series evolves sample after sample.

Apart from ``length`` they depend on the order of the samples. Every function maps a batch ``x``
of shape ``(n_series, N)`` to one value per row (see ``_common``); counts are returned as exact
integers in float64. "Above" and "below" the mean compare the deviation ``x_i - μ`` of
``_common.row_deviations`` with 0: a constant series has no sample above or below its mean.
"""

from __future__ import annotations

from typing import Annotated, Literal

import numba
import numpy as np
from pydantic import Field

from step_viability.features._common import Batch, Values, row_deviations


def length(x: Batch) -> Values:
    """Length ``N``: the number of samples, i.e. the step duration in ms at 1 kHz."""
    return np.full(x.shape[0], float(x.shape[1]))


@numba.njit(cache=True)
def _peaks(x: Batch, support: int) -> Values:
    n = x.shape[1]
    out = np.zeros(x.shape[0])
    for row in range(x.shape[0]):
        series = x[row]
        count = 0
        for i in range(support, n - support):
            peak = True
            for offset in range(1, support + 1):
                if not (series[i] > series[i - offset] and series[i] > series[i + offset]):
                    peak = False
                    break
            count += peak
        out[row] = count
    return out


def peaks(x: Batch, support: Annotated[int, Field(ge=1)] = 2) -> Values:
    """Number of peaks of support ``n`` (eq. 8 with ``n = 2``):
    ``P_n = Σ_{i=n+1}^{N-n} I(x_i > max(x_{i-n}, ..., x_{i-1}, x_{i+1}, ..., x_{i+n}))``.

    Strict on both sides, as tsfresh ``number_peaks(x, n)``; 0 when N < 2n + 1.
    """
    return _peaks(x, support)


@numba.njit(cache=True)
def _mean_crossings(x: Batch, strict: bool) -> Values:
    d = np.empty(x.shape[1])
    out = np.empty(x.shape[0])
    for row in range(x.shape[0]):
        row_deviations(x[row], d)
        count = 0
        for i in range(d.size - 1):
            if strict:
                count += (d[i] > 0.0 and d[i + 1] < 0.0) or (d[i] < 0.0 and d[i + 1] > 0.0)
            else:
                count += (d[i] > 0.0) != (d[i + 1] > 0.0)
        out[row] = count
    return out


def mean_crossings(x: Batch, ties: Literal["strict", "below"] = "strict") -> Values:
    """Number of crossings of the mean ``C_μ``.

    ``strict`` is eq. 9,
    ``Σ_{i=1}^{N-1} I((x_i > μ and x_{i+1} < μ) or (x_i < μ and x_{i+1} > μ))``:
    a pair with a sample equal to μ is not a crossing, so ``[1, 0, -1]`` (μ = 0) has none.
    ``below`` counts the changes of ``I(x_i > μ)``, a sample equal to μ counting as below it:
    tsfresh ``number_crossing_m(x, mean(x))``. Both agree when no sample equals μ.
    """
    return _mean_crossings(x, ties == "strict")


@numba.njit(cache=True)
def _longest_run(x: Batch, above: bool) -> Values:
    d = np.empty(x.shape[1])
    out = np.empty(x.shape[0])
    for row in range(x.shape[0]):
        row_deviations(x[row], d)
        run = 0
        best = 0
        for value in d:
            if (value > 0.0) if above else (value < 0.0):
                run += 1
                best = max(best, run)
            else:
                run = 0
        out[row] = best
    return out


def longest_run_above_mean(x: Batch) -> Values:
    """Longest run of consecutive samples above the mean (eq. 10):
    ``L₁ = max{j - i + 1 : x_k > μ for all i <= k <= j}``, 0 if no sample is above μ.

    Same as tsfresh ``longest_strike_above_mean``.
    """
    return _longest_run(x, True)


def longest_run_below_mean(x: Batch) -> Values:
    """Longest run of consecutive samples below the mean (eq. 11):
    ``L₂ = max{j - i + 1 : x_k < μ for all i <= k <= j}``, 0 if no sample is below μ.

    Same as tsfresh ``longest_strike_below_mean``.
    """
    return _longest_run(x, False)


@numba.njit(cache=True, fastmath={"reassoc", "contract"})
def _mean_abs_change(x: Batch) -> Values:
    out = np.empty(x.shape[0])
    for row in range(x.shape[0]):
        total = 0.0
        for i in range(x.shape[1] - 1):
            total += abs(x[row, i + 1] - x[row, i])
        out[row] = total / (x.shape[1] - 1)
    return out


def mean_abs_change(x: Batch) -> Values:
    """Mean absolute first difference (eq. 12): ``μ_Δx = (1/(N-1)) Σ_{i=1}^{N-1} |x_{i+1} - x_i|``.

    Same as tsfresh ``mean_abs_change``; NaN for N = 1 (no difference).
    """
    if x.shape[1] < 2:
        return np.full(x.shape[0], np.nan)
    return _mean_abs_change(x)


@numba.njit(cache=True, fastmath={"reassoc", "contract"})
def _mean_autocovariance(x: Batch, max_lag: int) -> Values:
    n_samples = x.shape[1]
    last_lag = min(max_lag, n_samples - 1)
    d = np.empty(n_samples)
    out = np.empty(x.shape[0])
    for row in range(x.shape[0]):
        row_deviations(x[row], d)
        total = 0.0
        for lag in range(last_lag + 1):
            products = 0.0
            for i in range(n_samples - lag):
                products += d[i] * d[i + lag]
            total += products / (n_samples - lag)
        out[row] = total / (last_lag + 1)
    return out


def autocorr_mean(x: Batch, max_lag: Annotated[int, Field(ge=0)] = 40) -> Values:
    """Mean of the autocorrelation function over lags 0..L (eqs. 13-14):
    ``R̂ = (1/(L'+1)) Σ_{l=0}^{L'} R(l)``, ``R(l) = (1/(N-l)) Σ_{i=1}^{N-l} (x_i - μ)(x_{i+l} - μ)``,
    with ``L = max_lag`` and ``L' = min(L, N-1)`` (lags without a pair are left out).

    ``R`` is the paper's unnormalised autocovariance: ``R(0) = σ²``, a constant series gives 0.
    tsfresh ``agg_autocorrelation(mean, maxlag=L)`` averages ``R(l)/σ²`` over ``l = 1..L'``
    instead: for ``σ² > 1e-10`` this feature equals ``σ² (1 + L'·tsfresh) / (L'+1)``.
    """
    return _mean_autocovariance(x, max_lag)
