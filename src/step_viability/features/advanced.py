"""Advanced features (paper, section 2.6.3): non-linearity, complexity and long-term memory.

Every function maps a batch ``x`` of shape ``(n_series, N)`` to one value per row (see
``_common``). The three scaling exponents (correlation dimension, Hurst, DFA) are least-squares
slopes of a log-log line, NaN when fewer than two points are left to fit and NaN for a constant
series. Their parameters mirror nolds 0.6.2 (``corr_dim``, ``hurst_rs``, ``dfa`` with
``fit="poly"``) so the same settings can be passed to both.
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import Annotated

import numba
import numpy as np
from pydantic import Field

from step_viability.features._common import Batch, Values, fit_slope
from step_viability.features.windows import (
    CORR_DIM_RADII,
    DFA_WINDOWS,
    HURST_WINDOWS,
    FloatArray,
    IntArray,
    LogSpacedRadii,
    LogSpacedWindows,
    read_only,
)

EPSILON = float(np.finfo(np.float64).eps)


def _nan(x: Batch) -> Values:
    return np.full(x.shape[0], np.nan)


@numba.njit(cache=True)
def _lagged_products(x: Batch, lag: int, reversal: bool) -> Values:
    terms = x.shape[1] - 2 * lag
    out = np.empty(x.shape[0])
    for row in range(x.shape[0]):
        series = x[row]
        total = 0.0
        for i in range(terms):
            first, second, third = series[i], series[i + lag], series[i + 2 * lag]
            if reversal:
                total += third * third * second - second * first * first
            else:
                total += first * second * third
        out[row] = total / terms
    return out


def tra(x: Batch, lag: Annotated[int, Field(ge=1)] = 1) -> Values:
    """Time-reversal asymmetry statistic (eq. 15):
    ``TRA(l) = (1/(N-2l)) Σ_{i=1}^{N-2l} (x_{i+2l}² x_{i+l} - x_{i+l} x_i²)``.

    Same as tsfresh ``time_reversal_asymmetry_statistic(x, l)`` for N > 2l; NaN for N <= 2l
    (empty sum), where tsfresh returns 0.
    """
    if x.shape[1] <= 2 * lag:
        return _nan(x)
    return _lagged_products(x, lag, True)


def c3(x: Batch, lag: Annotated[int, Field(ge=1)] = 1) -> Values:
    """C3 statistic (eq. 16): ``C₃(l) = (1/(N-2l)) Σ_{n=1}^{N-2l} x_n x_{n+l} x_{n+2l}``.

    Same as tsfresh ``c3(x, l)`` for N > 2l; NaN for N <= 2l (empty sum), where tsfresh returns 0.
    """
    if x.shape[1] <= 2 * lag:
        return _nan(x)
    return _lagged_products(x, lag, False)


@numba.njit(cache=True)
def _squared_thresholds(radii: FloatArray) -> FloatArray:
    """The largest s with ``fl(√s) <= r`` for each radius r: ``s <= t`` exactly when
    ``√s <= r`` in floating point, so distances can be binned without a square root."""
    thresholds = np.empty(radii.size)
    for k in range(radii.size):
        radius = radii[k]
        t = radius * radius
        while math.sqrt(t) > radius:
            t = np.nextafter(t, 0.0)
        while math.sqrt(np.nextafter(t, np.inf)) <= radius:
            t = np.nextafter(t, np.inf)
        thresholds[k] = t
    return thresholds


@numba.njit(cache=True)
def _correlation_dimension(
    x: Batch, emb_dim: int, lag: int, smallest_radius: FloatArray, powers: FloatArray
) -> Values:
    n_points = x.shape[1] - (emb_dim - 1) * lag
    n_radii = powers.size
    points = np.empty((emb_dim, n_points))
    projection = np.empty(n_points)
    key = np.empty(n_points)
    log_radius = np.empty(n_radii)
    log_sum = np.empty(n_radii)
    out = np.empty(x.shape[0])
    for row in range(x.shape[0]):
        series = x[row]
        highest, lowest = series.max(), series.min()
        if highest == lowest:
            out[row] = np.nan
            continue
        amplitude = max(abs(highest), abs(lowest))
        radii = smallest_radius[row] * powers
        # bounds[n_radii] = inf ends every search below
        bounds = np.empty(n_radii + 1)
        bounds[:n_radii] = _squared_thresholds(radii)
        bounds[n_radii] = np.inf
        # Lookup table over squared-distance cells of at most half the smallest gap between
        # bounds: the first[c] bounds lie below every value of cell c and at most one more
        # bound falls in the cell, unless the table had to be capped (coarse).
        largest = bounds[n_radii - 1]
        needed_cells = int(math.ceil(2.0 * largest / (bounds[1] - bounds[0]))) + 1
        n_cells = min(1 << 16, needed_cells)
        coarse = needed_cells > n_cells
        cells_per_unit = n_cells / largest
        bounds_per_cell = np.zeros(n_cells + 2, dtype=np.int64)
        for k in range(n_radii):
            bounds_per_cell[min(int(bounds[k] * cells_per_unit), n_cells) + 1] += 1
        first = np.cumsum(bounds_per_cell)
        # Delay vectors X_i = (x_i, x_{i+τ}, ..., x_{i+(d-1)τ}) sorted by their projection on the
        # diagonal, u_i = Σ_e X_i[e] / √d: |u_i - u_j| <= ‖X_i - X_j‖, so the scan from X_i
        # stops at the first u_j beyond the largest radius (plus the rounding of u).
        for i in range(n_points):
            projection[i] = 0.0
            for e in range(emb_dim):
                projection[i] += series[i + e * lag]
            projection[i] /= math.sqrt(emb_dim)
        order = np.argsort(projection)
        for p in range(n_points):
            key[p] = projection[order[p]]
            for e in range(emb_dim):
                points[e, p] = series[order[p] + e * lag]
        rounding = 4.0 * (emb_dim + 2) * EPSILON * math.sqrt(emb_dim) * amplitude
        reach = radii[n_radii - 1] * (1.0 + 1e-12) + rounding
        within = np.zeros(n_radii + 1, dtype=np.int64)
        for p in range(n_points):
            for q in range(p + 1, n_points):
                if key[q] - key[p] > reach:
                    break
                squared = 0.0
                for e in range(emb_dim):
                    gap = points[e, q] - points[e, p]
                    squared += gap * gap
                k = first[min(int(squared * cells_per_unit), n_cells)]
                k += squared > bounds[k]
                if coarse:
                    while squared > bounds[k]:
                        k += 1
                within[k] += 1
        fitted = 0
        pairs = 0
        for k in range(n_radii):
            pairs += within[k]
            if pairs > 0:
                log_radius[fitted] = math.log(radii[k])
                log_sum[fitted] = math.log(2.0 * pairs / (n_points * (n_points - 1.0)))
                fitted += 1
        out[row] = fit_slope(log_radius, log_sum, fitted)
    return out


def corr_dim(
    x: Batch,
    emb_dim: Annotated[int, Field(ge=1)] = 2,
    lag: Annotated[int, Field(ge=1)] = 1,
    radii: LogSpacedRadii = CORR_DIM_RADII,
) -> Values:
    """Correlation dimension ``C_d`` by Grassberger–Procaccia (eqs. 17-18): the least-squares
    slope of ``log C(r_k)`` on ``log r_k`` over the radii with ``C(r_k) > 0``, where
    ``C(r) = (1/(M(M-1))) Σ_{i≠j} I(‖X_i - X_j‖₂ <= r)`` over the ``M = N - (d-1)τ`` delay
    vectors ``X_i = (x_i, x_{i+τ}, ..., x_{i+(d-1)τ})``, ``d = emb_dim``, ``τ = lag``.

    Eq. 18 leaves out the self-pairs ``i = j``; nolds ``corr_dim`` counts them (its distance
    matrix has zeros on the diagonal), i.e. its ``C(r)`` is this one plus ``1/(M-1)``.
    NaN for a constant series, for M < 2 and when fewer than two radii have ``C(r) > 0``.
    """
    n_points = x.shape[1] - (emb_dim - 1) * lag
    if n_points < 2:
        return _nan(x)
    smallest_radius = radii.min * np.std(x, axis=1, ddof=1)
    return _correlation_dimension(x, emb_dim, lag, smallest_radius, radii.powers())


@numba.njit(cache=True, fastmath=False)  # explicit: never inherit a caller's fastmath
def _all_equal(values: FloatArray) -> bool:
    """Whether every value equals the first: a window of equal samples, whose deviations from
    a float mean need not be 0 (the mean of 8 x 0.531 can miss 0.531)."""
    first = values[0]
    for i in range(1, values.size):  # noqa: SIM110 (a loop that stops early, which numba compiles)
        if values[i] != first:
            return False
    return True


@numba.njit(cache=True, fastmath={"reassoc", "contract"})
def _rescaled_range_exponent(
    x: Batch, sizes: IntArray, log_expected: FloatArray, ddof: int, corrected: bool
) -> Values:
    n_samples = x.shape[1]
    log_size = np.empty(sizes.size)
    log_rs = np.empty(sizes.size)
    out = np.empty(x.shape[0])
    for row in range(x.shape[0]):
        series = x[row]
        if series.max() == series.min():
            out[row] = np.nan
            continue
        fitted = 0
        for j in range(sizes.size):
            size = sizes[j]
            ratio_sum = 0.0
            ratios = 0
            for start in range(0, (n_samples // size) * size, size):
                segment = series[start : start + size]
                if _all_equal(segment):
                    continue  # R = 0 exactly (left out), whatever the rounding of the mean
                segment_mean = segment.sum() / size
                profile = 0.0
                highest = -np.inf
                lowest = np.inf
                squares = 0.0
                for value in segment:
                    profile += value - segment_mean
                    highest = max(highest, profile)
                    lowest = min(lowest, profile)
                    squares += (value - segment_mean) ** 2
                spread = math.sqrt(squares / (size - ddof))
                if highest != lowest and spread > 0.0:
                    ratio_sum += (highest - lowest) / spread
                    ratios += 1
            if ratios > 0:
                log_size[fitted] = math.log(size)
                log_rs[fitted] = math.log(ratio_sum / ratios) - log_expected[j]
                fitted += 1
        slope = fit_slope(log_size, log_rs, fitted)
        out[row] = slope + 0.5 if corrected else slope
    return out


def expected_rescaled_range(size: int) -> float:
    """Anis–Lloyd–Peters expectation of ``R/S`` for white noise over windows of ``n`` samples:
    ``E[R/S]_n = ((n - 1/2)/n) · Γ((n-1)/2) / (√π Γ(n/2)) · Σ_{i=1}^{n-1} √((n-i)/i)``.

    Γ ratio from ``lgamma``; nolds switches to the asymptote ``1/√(nπ/2)`` above n = 340.
    """
    gamma_ratio = math.exp(math.lgamma((size - 1) / 2) - math.lgamma(size / 2)) / math.sqrt(math.pi)
    i = np.arange(1, size)
    return (size - 0.5) / size * gamma_ratio * float(np.sum(np.sqrt((size - i) / i)))


def hurst_rs(
    x: Batch,
    windows: LogSpacedWindows = HURST_WINDOWS,
    corrected: bool = False,
    unbiased: bool = False,
) -> Values:
    """Hurst exponent ``H`` by rescaled range (eqs. 19-21): the least-squares slope of
    ``log (R/S)_n`` on ``log n`` over the window sizes ``n``, where ``(R/S)_n`` is the mean of
    ``R/S`` over the ``⌊N/n⌋`` consecutive windows of n samples (the tail is dropped),
    ``R = max_i Y_i - min_i Y_i`` with ``Y_i = Σ_{j<=i} (x_j - x̄)`` and
    ``S = √((1/(n - ddof)) Σ (x_j - x̄)²``, x̄ the window mean.

    Windows with ``R = 0``, i.e. whose samples are all equal, are left out. They are found by
    comparing the samples: about a float mean that misses their value (0.531, say) the profile
    of such a window grows linearly and ``R/S = n - 1`` (ddof 0). ``unbiased`` uses
    ``ddof = 1`` (nolds' default); the paper's eq. 21 is ``ddof = 0``. ``corrected`` subtracts
    ``log E[R/S]_n`` of white noise (``expected_rescaled_range``) before the fit and adds 0.5 to
    the slope (nolds' default). Equals nolds ``hurst_rs(x, nvals=windows, fit="poly",
    corrected, unbiased)`` except on windows of equal samples whose ``np.mean`` misses their
    value, where nolds averages in that ``R/S = n - 1``.
    """
    sizes = windows.sizes(x.shape[1])
    if sizes.size < 2:
        return _nan(x)
    log_expected = np.zeros(sizes.size)
    if corrected:
        log_expected = np.log([expected_rescaled_range(int(n)) for n in sizes])
    return _rescaled_range_exponent(x, sizes, log_expected, 1 if unbiased else 0, corrected)


@lru_cache(maxsize=1024)
def _detrending_bases(sizes: tuple[int, ...], order: int) -> tuple[FloatArray, IntArray]:
    """Orthonormal bases of the polynomials of degree <= order on n equally spaced points: one
    ``(order+1, n)`` block per window size (a basis vector per row), concatenated, and the start
    of each block."""
    blocks = []
    for size in sizes:
        t = np.linspace(-1.0, 1.0, size)
        q, _ = np.linalg.qr(np.vander(t, order + 1, increasing=True))
        blocks.append(q.T.ravel())
    starts = np.cumsum([0] + [block.size for block in blocks])[:-1]
    return read_only(np.concatenate(blocks)), read_only(starts.astype(np.int64))


@numba.njit(cache=True, fastmath={"reassoc", "contract"})
def _fluctuation_exponent(
    x: Batch, sizes: IntArray, bases: FloatArray, base_starts: IntArray, terms: int, overlap: bool
) -> Values:
    n_samples = x.shape[1]
    log_size = np.empty(sizes.size)
    log_fluctuation = np.empty(sizes.size)
    walk = np.empty(n_samples)
    residual = np.empty(n_samples)
    out = np.empty(x.shape[0])
    for row in range(x.shape[0]):
        series = x[row]
        if series.max() == series.min():
            out[row] = np.nan
            continue
        series_mean = series.sum() / n_samples
        total = 0.0
        for i in range(n_samples):
            total += series[i] - series_mean
            walk[i] = total
        fitted = 0
        for j in range(sizes.size):
            size = sizes[j]
            if size <= terms:
                continue  # the trend polynomial goes through every point: nothing fluctuates
            basis = bases[base_starts[j] : base_starts[j] + terms * size].reshape((terms, size))
            step = size // 2 if overlap else size
            last_start = n_samples - size - 1 if overlap else n_samples - size
            squares_sum = 0.0
            windows = 0
            for start in range(0, last_start + 1, step):
                windows += 1
                if terms > 1 and _all_equal(series[start + 1 : start + size]):
                    continue  # the profile is a line, which the trend fits: F(ν, n) = 0 exactly
                offset = walk[start]
                for k in range(size):
                    residual[k] = walk[start + k] - offset
                for t in range(terms):  # remove the projection on each basis vector in turn
                    coefficient = 0.0
                    for k in range(size):
                        coefficient += basis[t, k] * residual[k]
                    for k in range(size):
                        residual[k] -= coefficient * basis[t, k]
                squares = 0.0
                for k in range(size):
                    squares += residual[k] * residual[k]
                squares_sum += squares / size
            if windows > 0:
                fluctuation = math.sqrt(squares_sum / windows)
                if fluctuation > 0.0:
                    log_size[fitted] = math.log(size)
                    log_fluctuation[fitted] = math.log(fluctuation)
                    fitted += 1
        out[row] = fit_slope(log_size, log_fluctuation, fitted)
    return out


def dfa(
    x: Batch,
    windows: LogSpacedWindows = DFA_WINDOWS,
    order: Annotated[int, Field(ge=0)] = 1,
    overlap: bool = False,
) -> Values:
    """Detrended fluctuation analysis exponent ``α`` (eqs. 22-24): the least-squares slope of
    ``log F(n)`` on ``log n`` over the window sizes ``n`` with ``F(n) > 0``, where the profile is
    ``Y(m) = Σ_{k<=m} (x_k - μ)``, ``F(ν, n)² = (1/n) Σ_{m=1}^{n} (Y((ν-1)n + m) - P_ν(m))²`` with
    ``P_ν`` the least-squares polynomial of degree ``order`` on window ν, and
    ``F(n) = √((1/N_n) Σ_ν F(ν, n)²)``.

    Without ``overlap`` the ``N_n = ⌊N/n⌋`` windows are consecutive (eq. 23; the tail is dropped);
    with it they start every ``⌊n/2⌋`` samples at ``s < N - n``, as nolds does (which leaves out a
    window ending exactly at N). Window sizes ``n <= order + 1`` are left out (the polynomial
    fits them exactly). Equals nolds ``dfa(x, nvals=windows, overlap, order, fit_trend="poly",
    fit_exp="poly")``, except where the profile is exactly a line over a window: over equal
    samples ``x_{s+1} = ... = x_{s+n-1}`` the trend of ``order >= 1`` fits it and
    ``F(ν, n) = 0`` (found by comparing the samples; in floating point the profile is a line
    only up to rounding, and nolds fits ``log F(n)`` of that rounding when every window of a
    size is one).
    """
    sizes = windows.sizes(x.shape[1])
    if sizes.size < 2:
        return _nan(x)
    bases, base_starts = _detrending_bases(tuple(int(n) for n in sizes), order)
    return _fluctuation_exponent(x, sizes, bases, base_starts, order + 1, overlap)
