"""Every feature against an oracle: tsfresh 0.21.2's calculator or nolds 0.6.2 (fit="poly", same
windows and radii), rtol 1e-9 / 1e-8, on random, trending, short, constant and tie-at-the-mean
series. Where our definition differs (the paper's formula, or the NaN policy) the test says how,
checks our value against an exact recomputation and checks the precise relation to the oracle.
"""

from __future__ import annotations

import itertools
import math
import warnings
from fractions import Fraction

import nolds
import numpy as np
import pytest
from tsfresh.feature_extraction import feature_calculators as fc

from step_viability.features.registry import bind_feature
from step_viability.features.synthetic import synthetic_step
from step_viability.features.windows import LogSpacedRadii, LogSpacedWindows

TSFRESH_RTOL = 1e-9
NOLDS_RTOL = 1e-8
NOLDS_ATOL = 1e-12  # the exponents are O(1); a slope that is 0 comes out as rounding noise

_rng = np.random.default_rng(20241107)
# mean exactly 1, with samples equal to it between, before and after crossings
TIE_PATTERN = 1.0 + np.array([1, 0, -1, 0, 1, 0, 0, -1, 1, -1, 0, 2, -2, 0], dtype=float)
LONG = {
    "random": _rng.normal(size=300),
    "trending": 0.02 * np.arange(300) + _rng.normal(scale=0.3, size=300),
    "tie_at_mean": np.tile(TIE_PATTERN, 20),
    # gait-like: CoM_y is an offset of 0.5 m with millimetre variations
    **{f"gait_{name}": x for name, x in synthetic_step(400, np.random.default_rng(3)).items()},
}
SHORT = {f"short_{n}": _rng.normal(size=n) for n in (1, 2, 3, 4, 5, 10, 11)}
CONSTANT = {
    "constant": np.full(64, 2.0),
    # np.mean of 64 x 0.1 is 0.09999999999999999: every sample is "above" it for numpy
    "constant_rounded_mean": np.full(64, 0.1),
}
KINDS = {**LONG, **SHORT, **CONSTANT}


def ours(name: str, x: np.ndarray, **params) -> float:
    """Our feature on one series; any warning it emits fails the test."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        return float(bind_feature(name, params)(np.asarray(x, dtype=float)[np.newaxis])[0])


def reference(function, *args, **kwargs) -> float:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return float(function(*args, **kwargs))


# (our feature, its parameters, tsfresh calculator as a function of x)
SAME_AS_TSFRESH = [
    ("mean", {}, fc.mean),
    ("variance", {}, fc.variance),
    ("skewness", {"bias_corrected": True}, fc.skewness),
    ("kurtosis", {"excess": True, "bias_corrected": True}, fc.kurtosis),
    ("minimum", {}, fc.minimum),
    ("maximum", {}, fc.maximum),
    ("quantile", {"q": 0.1, "method": "linear"}, lambda x: fc.quantile(x, 0.1)),
    ("length", {}, fc.length),
    ("peaks", {"support": 2}, lambda x: fc.number_peaks(x, 2)),
    ("peaks", {"support": 1}, lambda x: fc.number_peaks(x, 1)),
    ("mean_crossings", {"ties": "below"}, lambda x: fc.number_crossing_m(x, np.mean(x))),
    ("longest_run_above_mean", {}, fc.longest_strike_above_mean),
    ("longest_run_below_mean", {}, fc.longest_strike_below_mean),
    ("mean_abs_change", {}, fc.mean_abs_change),
    ("tra", {"lag": 1}, lambda x: fc.time_reversal_asymmetry_statistic(x, 1)),
    ("tra", {"lag": 5}, lambda x: fc.time_reversal_asymmetry_statistic(x, 5)),
    ("c3", {"lag": 1}, lambda x: fc.c3(x, 1)),
    ("c3", {"lag": 5}, lambda x: fc.c3(x, 5)),
]


def _differs_by_definition(name: str, params: dict, kind: str) -> bool:
    """The cases tested separately below, where tsfresh and we differ on purpose."""
    if name in ("tra", "c3") and KINDS[kind].size <= 2 * params["lag"]:
        return True  # empty sum: we say NaN, tsfresh 0.0
    return name.startswith("longest_run") and kind == "constant_rounded_mean"


@pytest.mark.parametrize(
    ("name", "params", "calculator", "kind"),
    [
        pytest.param(name, params, calculator, kind, id=f"{name}{sorted(params.items())}-{kind}")
        for name, params, calculator in SAME_AS_TSFRESH
        for kind in KINDS
        if not _differs_by_definition(name, params, kind)
    ],
)
def test_feature_equals_tsfresh(name, params, calculator, kind):
    x = KINDS[kind]
    np.testing.assert_allclose(
        ours(name, x, **params), reference(calculator, x), rtol=TSFRESH_RTOL, atol=0.0
    )


@pytest.mark.parametrize(("lag", "n"), [(1, 1), (1, 2), (5, 3), (5, 10)])
def test_lagged_statistics_of_too_short_series_are_nan_where_tsfresh_says_zero(lag, n):
    x = _rng.normal(size=n)
    # eqs. 15-16 average over N - 2l terms: none are left, the mean is undefined
    assert math.isnan(ours("tra", x, lag=lag)) and math.isnan(ours("c3", x, lag=lag))
    assert fc.time_reversal_asymmetry_statistic(x, lag) == 0.0 and fc.c3(x, lag) == 0.0


def test_runs_of_a_constant_series_are_zero_where_tsfresh_follows_the_rounding_of_the_mean():
    x = CONSTANT["constant_rounded_mean"]
    assert np.mean(x) < 0.1  # numpy rounds the mean just below every sample
    assert fc.longest_strike_above_mean(x) == x.size and fc.longest_strike_below_mean(x) == 0
    # no sample of a constant series is above or below its mean
    assert ours("longest_run_above_mean", x) == 0.0 and ours("longest_run_below_mean", x) == 0.0


def _central_moment(x: np.ndarray, k: int) -> float:
    return float(np.mean((x - np.mean(x)) ** k))


@pytest.mark.parametrize("kind", list(KINDS))
def test_skewness_is_eq3_and_relates_to_tsfresh_by_the_sample_size_correction(kind):
    x = KINDS[kind]
    m2 = _central_moment(x, 2)
    value = ours("skewness", x)
    if x.max() == x.min():
        assert math.isnan(value) and math.isnan(reference(fc.skewness, x))
        return
    np.testing.assert_allclose(value, _central_moment(x, 3) / m2**1.5, rtol=1e-9, atol=1e-15)
    n = x.size
    if n >= 3:  # pandas' G1 = g1 sqrt(N(N-1)) / (N-2)
        expected = reference(fc.skewness, x) * (n - 2) / math.sqrt(n * (n - 1))
        np.testing.assert_allclose(value, expected, rtol=TSFRESH_RTOL, atol=1e-15)


@pytest.mark.parametrize("kind", list(KINDS))
def test_kurtosis_is_eq4_minus_3_and_relates_to_tsfresh_by_the_sample_size_correction(kind):
    x = KINDS[kind]
    value, plain = ours("kurtosis", x), ours("kurtosis", x, excess=False)
    if x.max() == x.min():
        assert math.isnan(value) and math.isnan(plain) and math.isnan(reference(fc.kurtosis, x))
        return
    beta2 = _central_moment(x, 4) / _central_moment(x, 2) ** 2
    np.testing.assert_allclose(plain, beta2, rtol=1e-9)  # eq. 4: 3 for a Gaussian
    np.testing.assert_allclose(value, beta2 - 3.0, rtol=1e-9, atol=1e-12)  # the text: 0
    n = x.size
    if n >= 4:  # pandas' G2 = ((N+1) g2 + 6)(N-1) / ((N-2)(N-3)), g2 = beta2 - 3
        g2 = reference(fc.kurtosis, x) * (n - 2) * (n - 3) / (n - 1)
        np.testing.assert_allclose((n + 1) * value + 6, g2, rtol=TSFRESH_RTOL, atol=1e-12)


@pytest.mark.parametrize("kind", list(KINDS))
def test_quantile_is_the_order_statistic_of_eq7(kind):
    x = KINDS[kind]
    n = x.size
    # eq. 7: x'_{ceil(0.1 (N-1) + 1)}, 1-based; ceil((N-1)/10) 0-based, in exact arithmetic
    assert ours("quantile", x, q=0.1) == np.sort(x)[-(-(n - 1) // 10)]
    if (n - 1) % 10 == 0:  # no interpolation to do: tsfresh's linear quantile agrees
        assert ours("quantile", x, q=0.1) == reference(fc.quantile, x, 0.1)


def test_quantile_picks_numpys_order_statistics_for_every_length():
    x = _rng.normal(size=(3, 120))
    for n in range(1, 121):
        for q in (0.0, 0.1, 0.25, 0.37, 0.5, 0.9, 1.0):
            rows = x[:, :n].copy()
            for method in ("higher", "linear"):
                value = bind_feature("quantile", {"q": q, "method": method})(rows)
                expected = np.quantile(rows, q, axis=1, method=method)
                np.testing.assert_allclose(value, expected, rtol=1e-12, err_msg=f"{n} {q}")


def test_quantile_differs_from_tsfresh_by_interpolation_between_order_statistics():
    x = LONG["random"]  # q (N-1) = 29.9: 90 % of the way from x'_29 to x'_30 (0-based)
    s = np.sort(x)
    assert ours("quantile", x, q=0.1) == s[30]
    np.testing.assert_allclose(reference(fc.quantile, x, 0.1), s[29] + 0.9 * (s[30] - s[29]))


def _eq9_crossings(x: np.ndarray) -> int:
    mu = np.mean(x)
    return sum(
        (x[i] > mu and x[i + 1] < mu) or (x[i] < mu and x[i + 1] > mu) for i in range(x.size - 1)
    )


def test_mean_crossings_of_eq9_skip_samples_at_the_mean_which_tsfresh_counts_as_below():
    # deviations + 0 - 0 + 0 0 - + - 0 + - 0: direct sign changes at (7,8), (8,9), (11,12)
    assert ours("mean_crossings", TIE_PATTERN) == 3 == _eq9_crossings(TIE_PATTERN)
    # tsfresh counts the changes of x > mean, a sample equal to the mean counting as below
    assert ours("mean_crossings", TIE_PATTERN, ties="below") == 7
    assert fc.number_crossing_m(TIE_PATTERN, np.mean(TIE_PATTERN)) == 7


@pytest.mark.parametrize("kind", list(KINDS))
def test_mean_crossings_equal_eq9(kind):
    x = KINDS[kind]
    assert ours("mean_crossings", x) == _eq9_crossings(x)
    if not np.any(x == np.mean(x)):  # without ties both conventions count the same
        assert ours("mean_crossings", x) == reference(fc.number_crossing_m, x, np.mean(x))


def _eq13_autocorrelation(x: np.ndarray, max_lag: int) -> float:
    n, d = x.size, x - np.mean(x)
    lags = range(min(max_lag, n - 1) + 1)
    return float(
        np.mean([sum(d[i] * d[i + lag] for i in range(n - lag)) / (n - lag) for lag in lags])
    )


@pytest.mark.parametrize("max_lag", [0, 3, 40])
@pytest.mark.parametrize("kind", list(KINDS))
def test_autocorr_mean_is_eq13_with_lag_0_and_unnormalised_r(kind, max_lag):
    x = KINDS[kind]
    value = ours("autocorr_mean", x, max_lag=max_lag)
    np.testing.assert_allclose(value, _eq13_autocorrelation(x, max_lag), rtol=1e-9, atol=1e-15)
    # tsfresh averages R(l)/sigma^2 over l = 1..L' without lag 0, where R(0)/sigma^2 = 1
    variance, last = np.var(x), min(max_lag, x.size - 1)
    if max_lag == 0 or variance < 1e-10:
        return
    tsfresh = reference(
        lambda: fc.agg_autocorrelation(x, [{"f_agg": "mean", "maxlag": max_lag}])[0][1]
    )
    expected = variance * (1.0 + last * tsfresh) / (last + 1)
    np.testing.assert_allclose(value, expected, rtol=TSFRESH_RTOL, atol=1e-15)


def test_autocorr_mean_of_a_small_but_varying_series_where_tsfresh_returns_zero():
    x = 1e-6 * LONG["random"]  # variance 1e-12, under tsfresh's absolute threshold 1e-10
    tsfresh = fc.agg_autocorrelation(x, [{"f_agg": "mean", "maxlag": 40}])[0][1]
    assert tsfresh == 0.0
    np.testing.assert_allclose(
        ours("autocorr_mean", x, max_lag=40), _eq13_autocorrelation(x, 40), rtol=1e-9
    )


# --- nolds -------------------------------------------------------------------------------------


def _nolds_windows(windows: LogSpacedWindows, n: int) -> list[int]:
    return nolds.logarithmic_n(windows.min, windows.max_fraction * n, windows.factor)


@pytest.mark.parametrize("unbiased", [False, True])
@pytest.mark.parametrize("corrected", [False, True])
@pytest.mark.parametrize(
    "windows",
    [
        LogSpacedWindows(min=8, max_fraction=0.25, factor=1.2),
        LogSpacedWindows(min=4, max_fraction=0.5, factor=1.5),
    ],
)
@pytest.mark.parametrize("kind", list(LONG))
def test_hurst_rs_equals_nolds(kind, windows, corrected, unbiased):
    x = LONG[kind]
    expected = nolds.hurst_rs(
        x, nvals=_nolds_windows(windows, x.size), fit="poly", corrected=corrected, unbiased=unbiased
    )
    value = ours("hurst_rs", x, windows=windows, corrected=corrected, unbiased=unbiased)
    np.testing.assert_allclose(value, expected, rtol=NOLDS_RTOL, atol=NOLDS_ATOL)


@pytest.mark.parametrize("overlap", [False, True])
@pytest.mark.parametrize("order", [0, 1, 2])
@pytest.mark.parametrize(
    "windows",
    [
        LogSpacedWindows(min=4, max_fraction=0.1, factor=1.2),
        LogSpacedWindows(min=5, max_fraction=0.3, factor=1.5),
    ],
)
@pytest.mark.parametrize("kind", list(LONG))
def test_dfa_equals_nolds(kind, windows, order, overlap):
    x = LONG[kind]
    expected = nolds.dfa(
        x,
        nvals=_nolds_windows(windows, x.size),
        overlap=overlap,
        order=order,
        fit_trend="poly",
        fit_exp="poly",
    )
    value = ours("dfa", x, windows=windows, order=order, overlap=overlap)
    np.testing.assert_allclose(value, expected, rtol=NOLDS_RTOL, atol=NOLDS_ATOL)


def test_dfa_leaves_out_windows_the_trend_fits_exactly_where_nolds_fits_rounding_noise():
    x, windows, order = LONG["random"], LogSpacedWindows(min=4, max_fraction=0.1, factor=1.2), 3
    sizes = _nolds_windows(windows, x.size)
    assert sizes[0] == order + 1  # a cubic through 4 points: F(4) is 0 up to rounding
    value = ours("dfa", x, windows=windows, order=order)
    common = {"overlap": False, "order": order, "fit_trend": "poly", "fit_exp": "poly"}
    np.testing.assert_allclose(
        value, nolds.dfa(x, nvals=sizes[1:], **common), rtol=NOLDS_RTOL, atol=NOLDS_ATOL
    )
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        slope, (_, log_fluctuation, _) = nolds.dfa(x, nvals=sizes, debug_data=True, **common)
    assert log_fluctuation[0] < -30  # what nolds fits at n = 4
    assert abs(slope - value) > 0.1


def _pairs_within(x: np.ndarray, emb_dim: int, lag: int, radii: np.ndarray) -> np.ndarray:
    """Eq. 18's sum over i != j, halved: pairs of delay vectors within each radius (brute force)."""
    m = x.size - (emb_dim - 1) * lag
    vectors = np.stack([x[e * lag : e * lag + m] for e in range(emb_dim)], axis=1)
    distances = np.sqrt(((vectors[:, None, :] - vectors[None, :, :]) ** 2).sum(axis=2))
    upper = distances[np.triu_indices(m, k=1)]
    return np.array([np.count_nonzero(upper <= r) for r in radii])


def _slope(log_r: np.ndarray, log_c: np.ndarray) -> float:
    return float(np.polyfit(log_r, log_c, 1)[0])


CORR_DIM_KINDS = {**LONG, "short_10": SHORT["short_10"], "short_11": SHORT["short_11"]}


@pytest.mark.parametrize(("emb_dim", "lag"), [(1, 1), (2, 1), (3, 2), (4, 5)])
@pytest.mark.parametrize("kind", list(CORR_DIM_KINDS))
def test_corr_dim_is_eq18_without_self_pairs_which_nolds_counts(kind, emb_dim, lag):
    x = CORR_DIM_KINDS[kind]
    spec = LogSpacedRadii(min=0.1, max=0.5, factor=1.03)
    sd = np.std(x, ddof=1)
    rvals = nolds.logarithmic_r(spec.min * sd, spec.max * sd, spec.factor)
    value = ours("corr_dim", x, emb_dim=emb_dim, lag=lag, radii=spec)
    m = x.size - (emb_dim - 1) * lag
    if m < 2:  # fewer than two delay vectors: no pair at all
        assert math.isnan(value)
        with pytest.raises(ValueError):
            nolds.corr_dim(x, emb_dim, lag=lag, rvals=rvals, fit="poly")
        return
    # exact recomputation of eqs. 17-18 over the radii with C(r) > 0
    pairs = _pairs_within(x, emb_dim, lag, np.array(rvals))
    kept = pairs > 0
    if kept.sum() < 2:
        assert math.isnan(value)
    else:
        exact = _slope(np.log(rvals)[kept], np.log(2.0 * pairs[kept] / (m * (m - 1))))
        np.testing.assert_allclose(value, exact, rtol=NOLDS_RTOL, atol=NOLDS_ATOL)
    # nolds' C(r) sums its whole distance matrix, diagonal zeros included: our C(r) + 1/(M-1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        slope, (_, log_c, _) = nolds.corr_dim(
            x, emb_dim, lag=lag, rvals=rvals, fit="poly", debug_data=True
        )
    np.testing.assert_array_equal(np.rint((np.exp(log_c) * m * (m - 1) - m) / 2), pairs)
    if np.unique(pairs[kept]).size > 1:  # C(r) varies: the M self-pairs flatten nolds' slope
        assert slope < value


PIECEWISE_SAMPLES = 180


def _piecewise_constant(run: int) -> np.ndarray:
    """180 samples in runs of ``run`` equal samples at the levels 0.53 + 0.001 k (k = 0, 1, ...):
    quantised data, whose levels are not binary fractions, so the float mean of a window of equal
    samples can miss their value."""
    return 0.53 + 0.001 * (np.arange(PIECEWISE_SAMPLES) // run)


def _exact_hurst_rs(x: np.ndarray, sizes: list[int], ddof: int) -> float:
    """Eqs. 19-21 in exact rational arithmetic on the doubles of x: the window mean, the profile
    Y, R and S² are Fractions, only R/S = R/√(S²) and the fit are rounded; windows with R = 0
    (exactly the windows of equal samples) are left out."""
    values = [Fraction(v) for v in x.tolist()]
    log_n, log_rs = [], []
    for n in sizes:
        ratios = []
        for start in range(0, len(values) // n * n, n):
            window = values[start : start + n]
            mean = sum(window) / n
            profile = list(itertools.accumulate(v - mean for v in window))
            r = max(profile) - min(profile)
            if r != 0:
                squares = sum((v - mean) ** 2 for v in window)
                ratios.append(float(r) / math.sqrt(squares / (n - ddof)))
        if ratios:
            log_n.append(math.log(n))
            log_rs.append(math.log(math.fsum(ratios) / len(ratios)))
    return _slope(np.array(log_n), np.array(log_rs))


@pytest.mark.parametrize("unbiased", [False, True])
@pytest.mark.parametrize("run", [10, 12, 15, 18, 20, 30, 36, 45])
def test_hurst_rs_leaves_out_windows_of_equal_samples_exactly(run, unbiased):
    """A window of equal samples has R = 0 (left out); computed about a float mean that misses
    their value, its profile grows linearly and R/S = n - 1 (ddof 0) instead.

    The issue's series ("levels 0.53 + 0.001 k, N = 180": ours 0.9453, nolds 0.9404, exact
    1.0369) is not reproduced by equal runs of any length 1-90 at the default windows
    (8, 9, ..., 41). 18 levels x 10 samples is fine even before the fix (the float means of its
    constant windows happen to hit the level); 12 x 15, for instance, gave 0.9378 (nolds 0.9199)
    for the exact 0.9772, 10 x 18 gave 0.8964 (nolds 0.8777) for 0.9876. nolds takes np.mean of
    each window and has the same flaw: the oracle is the exact computation."""
    x = _piecewise_constant(run)
    sizes = _nolds_windows(LogSpacedWindows(min=8, max_fraction=0.25, factor=1.2), x.size)
    exact = _exact_hurst_rs(x, sizes, 1 if unbiased else 0)
    np.testing.assert_allclose(ours("hurst_rs", x, unbiased=unbiased), exact, rtol=0.0, atol=1e-9)


def _exact_detrended_squares(profile: list[Fraction], order: int) -> Fraction:
    """``Σ_m (Y(m) - P(m))²`` for the least-squares polynomial P of degree ``order`` through the
    points (m, Y(m)), m = 0..n-1: the normal equations solved by Gauss-Jordan elimination in
    rationals (their Gram matrix is positive definite for n > order: no pivoting needed)."""
    terms = order + 1
    powers = [[Fraction(m) ** p for p in range(terms)] for m in range(len(profile))]
    system = [
        [sum(row[i] * row[j] for row in powers) for j in range(terms)]
        + [sum(row[i] * y for row, y in zip(powers, profile, strict=True))]
        for i in range(terms)
    ]
    for c in range(terms):
        system[c] = [v / system[c][c] for v in system[c]]
        for r in range(terms):
            if r != c:
                factor = system[r][c]
                system[r] = [a - factor * b for a, b in zip(system[r], system[c], strict=True)]
    coefficients = [system[i][terms] for i in range(terms)]
    return sum(
        (y - sum(c * p for c, p in zip(coefficients, row, strict=True))) ** 2
        for row, y in zip(powers, profile, strict=True)
    )


def _exact_dfa(x: np.ndarray, sizes: list[int], order: int, overlap: bool) -> float:
    """Eqs. 22-24 in exact rational arithmetic on the doubles of x (μ, the profile, the trends
    and F(n)² are Fractions; only the logarithms and the fit are rounded), window sizes with
    F(n) = 0 or n <= order + 1 left out, the windows placed as ``dfa`` documents."""
    values = [Fraction(v) for v in x.tolist()]
    mean = sum(values) / len(values)
    walk = list(itertools.accumulate(v - mean for v in values))
    log_n, log_f = [], []
    for n in sizes:
        if n <= order + 1:
            continue
        step, last = (n // 2, len(values) - n - 1) if overlap else (n, len(values) - n)
        starts = range(0, last + 1, step)
        squares = [_exact_detrended_squares(walk[s : s + n], order) / n for s in starts]
        if squares and sum(squares) > 0:
            log_n.append(math.log(n))
            log_f.append(math.log(float(sum(squares) / len(squares))) / 2)
    return _slope(np.array(log_n), np.array(log_f))


@pytest.mark.parametrize("overlap", [False, True])
@pytest.mark.parametrize("order", [0, 1, 2])
@pytest.mark.parametrize("run", [4, 5, 6, 10, 12, 20])
def test_dfa_leaves_out_window_sizes_whose_profile_windows_are_all_linear(run, order, overlap):
    """A profile window over equal samples x_{s+1..s+n-1} is a line: for order >= 1 the trend
    fits it exactly, F(ν, n) = 0, and when every window of a size is such a line F(n) = 0 and n
    is left out. Computed in floating point the profile is a line only up to rounding, and the
    fit of log F(4) ≈ -37 made the slope 15.0 instead of 1.886 (run 4, order 1, no overlap;
    nolds 13.25: its polyfit trends leave the same rounding)."""
    x = _piecewise_constant(run)
    sizes = _nolds_windows(LogSpacedWindows(min=4, max_fraction=0.1, factor=1.2), x.size)
    exact = _exact_dfa(x, sizes, order, overlap)
    value = ours("dfa", x, order=order, overlap=overlap)
    np.testing.assert_allclose(value, exact, rtol=0.0, atol=1e-9)


@pytest.mark.parametrize("kind", list(CONSTANT))
def test_scaling_exponents_of_constant_series_are_nan(kind):
    """nolds: corr_dim raises for sd = 0, and fits rounding noise when np.mean rounds; Hurst and
    DFA are NaN for an exactly constant series but fit noise when the mean rounds."""
    x = CONSTANT[kind]
    for name in ("corr_dim", "hurst_rs", "dfa"):
        assert math.isnan(ours(name, x)), name
    windows = _nolds_windows(LogSpacedWindows(min=4, max_fraction=0.25, factor=1.2), x.size)
    hurst = reference(nolds.hurst_rs, x, nvals=windows, fit="poly", corrected=False)
    dfa = reference(nolds.dfa, x, nvals=windows, overlap=False, fit_exp="poly")
    if kind == "constant":
        assert math.isnan(hurst) and math.isnan(dfa)
        with pytest.raises(AssertionError):
            nolds.corr_dim(x, 2, fit="poly")
    else:
        assert np.isfinite(hurst) and np.isfinite(dfa)


@pytest.mark.parametrize("kind", list(SHORT))
def test_scaling_exponents_of_short_series_are_nan_where_nolds_cannot_run(kind):
    x = SHORT[kind]
    # the default windows (at most 0.25 N for Hurst, 0.1 N for DFA) leave fewer than two sizes
    for name in ("hurst_rs", "dfa"):
        assert math.isnan(ours(name, x)), name
    with pytest.raises(AssertionError):  # nolds.logarithmic_n needs max_n > min_n
        nolds.hurst_rs(
            x, nvals=_nolds_windows(LogSpacedWindows(min=8, max_fraction=0.25, factor=1.2), x.size)
        )
    if x.size < 2:
        assert math.isnan(ours("corr_dim", x))
        with pytest.raises((AssertionError, ValueError)), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            nolds.corr_dim(x, 2, fit="poly")


# --- properties --------------------------------------------------------------------------------

STATISTICAL = [
    ("mean", {}),
    ("variance", {}),
    ("skewness", {}),
    ("skewness", {"bias_corrected": True}),
    ("kurtosis", {}),
    ("kurtosis", {"excess": False, "bias_corrected": True}),
    ("minimum", {}),
    ("maximum", {}),
    ("quantile", {"q": 0.1}),
    ("quantile", {"q": 0.37, "method": "linear"}),
]
TEMPORAL = [
    ("peaks", {"support": 2}),
    ("mean_crossings", {}),
    ("mean_crossings", {"ties": "below"}),
    ("longest_run_above_mean", {}),
    ("longest_run_below_mean", {}),
    ("mean_abs_change", {}),
    ("autocorr_mean", {"max_lag": 40}),
]
SMOOTH = synthetic_step(400, np.random.default_rng(11))


@pytest.mark.parametrize("series", list(SMOOTH))
@pytest.mark.parametrize(("name", "params"), STATISTICAL)
def test_statistical_features_are_invariant_to_shuffling(name, params, series):
    x = SMOOTH[series]
    shuffled = np.random.default_rng(5).permutation(x)
    np.testing.assert_allclose(ours(name, shuffled, **params), ours(name, x, **params), rtol=1e-11)


@pytest.mark.parametrize("series", list(SMOOTH))
@pytest.mark.parametrize(("name", "params"), TEMPORAL)
def test_temporal_features_change_when_the_series_is_shuffled(name, params, series):
    x = SMOOTH[series]
    shuffled = np.random.default_rng(5).permutation(x)
    assert ours(name, shuffled, **params) != pytest.approx(ours(name, x, **params), rel=1e-3)
    assert ours("length", shuffled) == ours("length", x) == x.size  # the one exception
