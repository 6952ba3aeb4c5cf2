"""The C of every registry feature, keyed by its registry name: one emitter per feature
of ``features.registry``, which writes a ``static double sv_feature_<k>(x, n, w)`` with the
feature's validated parameters baked in as constants (and its tables), following the numba
and numpy implementations operation by operation (``c_export`` package docstring: fidelity).

:func:`validated` re-checks a column's feature against the registry before it is emitted
(``registry.registered``: the registry's function, parameters as its signature validates
them), so a hand-made ``BoundFeature`` cannot reach the C.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from fractions import Fraction
from typing import Any

import numpy as np

from step_viability.features import advanced
from step_viability.features.params import available_features
from step_viability.features.registry import BoundFeature, registered
from step_viability.serving.c_export.text import c_array, c_double, describe, template

INT_MAX = 2**31 - 1


def _clamp_int(value: int, highest: int = INT_MAX) -> int:
    return min(int(value), highest)


@dataclass
class CFeature:
    """The C of one feature: its definitions (tables and ``static double fn(x, n, w)``), the
    helpers it calls, and the doubles of workspace it needs as a C expression in ``n``."""

    code: str
    helpers: set[str] = field(default_factory=set)
    work: str = "0"


Emitter = Callable[[str, Mapping[str, Any], int], CFeature]
"""``emit(fn, params, table_samples)``: the C of a feature as function ``fn``."""


def _simple(fn: str, body: str, helpers: Sequence[str] = (), work: str = "0") -> CFeature:
    code = f"static double {fn}(const double *x, int n, double *w)\n{{\n{body}}}\n"
    return CFeature(code, set(helpers), work)


def _mean(fn: str, p: Mapping[str, Any], table_samples: int) -> CFeature:
    return _simple(fn, "    (void)w;\n    return sv_np_sum(x, n) / (double)n;\n", ["np_sum"])


def _variance(fn: str, p: Mapping[str, Any], table_samples: int) -> CFeature:
    return _simple(fn, "    return sv_np_var(x, n, 0, w);\n", ["np_var"], "n")


def _moments(power: int) -> str:
    factor = "value" if power == 3 else "square"
    return template(r"""    double squares = 0.0, powers = 0.0, m2, mp;
    sv_row_deviations(x, n, w);
    for (int i = 0; i < n; i++) {
        const double value = w[i];
        const double square = value * value;
        squares += square;
        powers += square * ${factor};
    }
    m2 = squares / (double)n;
    mp = powers / (double)n;
""", factor=factor)


def _standardised(fn: str, power: int, denominator: str, ratio: str, ending: str) -> CFeature:
    """:func:`_moments`, then a block computing ``ratio = mp / denominator`` (NaN for a zero
    ``denominator``) and ``ending``, which returns."""
    body = (_moments(power) + f"    {{\n        const double denominator = {denominator};\n"
            f"        const double {ratio} = denominator != 0.0 ? mp / denominator : NAN;\n"
            + ending + "    }\n")
    return _simple(fn, body, ["row_deviations"], "n")


def _skewness(fn: str, p: Mapping[str, Any], table_samples: int) -> CFeature:
    ending = ("        if (n < 3) {\n            return NAN;\n        }\n"
              "        return g1 * (sqrt((double)n * ((double)n - 1.0)) / ((double)n - 2.0));\n"
              if p["bias_corrected"] else "        return g1;\n")
    return _standardised(fn, 3, "pow(m2, 1.5)", "g1", ending)


def _kurtosis(fn: str, p: Mapping[str, Any], table_samples: int) -> CFeature:
    if p["bias_corrected"]:
        ending = ("        double g2;\n        if (n < 4) {\n            return NAN;\n        }\n"
                  "        g2 = (((double)n + 1.0) * (beta2 - 3.0) + 6.0) * ((double)n - 1.0)\n"
                  "             / (((double)n - 2.0) * ((double)n - 3.0));\n")
        ending += "        return g2;\n" if p["excess"] else "        return g2 + 3.0;\n"
    else:
        ending = "        return beta2 - 3.0;\n" if p["excess"] else "        return beta2;\n"
    return _standardised(fn, 4, "m2 * m2", "beta2", ending)


def _extremum(which: str) -> Emitter:
    def emit(fn: str, p: Mapping[str, Any], table_samples: int) -> CFeature:
        body = ("    double lowest, highest;\n    (void)w;\n"
                "    sv_min_max(x, n, &lowest, &highest);\n"
                f"    return {which};\n")
        return _simple(fn, body, ["min_max"])
    return emit


def _quantile(fn: str, p: Mapping[str, Any], table_samples: int) -> CFeature:
    q = Fraction(repr(p["q"]))
    if q.denominator >= 2**63:
        raise ValueError(
            f"quantile q={p['q']!r}: its decimal form {q.numerator}/{q.denominator} needs a "
            "denominator below 2^63 for the C export's exact q(N-1) (round q to at most 18 "
            "decimal places)")
    interpolate = "return lo + sv_ratio(rem, den) * (hi - lo);" if p["method"] == "linear" \
        else "return hi;"
    body = template(r"""
    /* h = q (N-1) with q = ${num}/${den} exactly, as _order_statistic_position */
    const uint64_t den = UINT64_C(${den});
    uint64_t rem;
    const int below = (int)sv_mul_div(UINT64_C(${num}), (uint64_t)(n - 1), den, &rem);
    double lo, hi;
    memcpy(w, x, (size_t)n * sizeof(double));
    lo = sv_select(w, n, below);
    if (rem == 0) {
        return lo;
    }
    hi = w[below + 1];
    for (int i = below + 2; i < n; i++) {
        if (w[i] < hi) {
            hi = w[i];
        }
    }
    ${interpolate}
""", num=q.numerator, den=q.denominator, interpolate=interpolate)
    helpers = ["select", "mul_div"] + (["ratio"] if p["method"] == "linear" else [])
    return _simple(fn, body, helpers, "n")


def _length(fn: str, p: Mapping[str, Any], table_samples: int) -> CFeature:
    return _simple(fn, "    (void)x;\n    (void)w;\n    return (double)n;\n")


def _peaks(fn: str, p: Mapping[str, Any], table_samples: int) -> CFeature:
    body = template(r"""    const int support = ${support};
    int count = 0;
    (void)w;
    for (int i = support; i < n - support; i++) {
        int peak = 1;
        for (int offset = 1; offset <= support; offset++) {
            if (!(x[i] > x[i - offset] && x[i] > x[i + offset])) {
                peak = 0;
                break;
            }
        }
        count += peak;
    }
    return (double)count;
""", support=_clamp_int(p["support"], 2**30))
    return _simple(fn, body)


def _mean_crossings(fn: str, p: Mapping[str, Any], table_samples: int) -> CFeature:
    test = ("(w[i] > 0.0 && w[i + 1] < 0.0) || (w[i] < 0.0 && w[i + 1] > 0.0)"
            if p["ties"] == "strict" else "(w[i] > 0.0) != (w[i + 1] > 0.0)")
    body = template(r"""    int count = 0;
    sv_row_deviations(x, n, w);
    for (int i = 0; i < n - 1; i++) {
        count += ${test};
    }
    return (double)count;
""", test=test)
    return _simple(fn, body, ["row_deviations"], "n")


def _longest_run(above: bool) -> Emitter:
    def emit(fn: str, p: Mapping[str, Any], table_samples: int) -> CFeature:
        body = template(r"""    int run = 0, best = 0;
    sv_row_deviations(x, n, w);
    for (int i = 0; i < n; i++) {
        if (w[i] ${op} 0.0) {
            run += 1;
            if (run > best) {
                best = run;
            }
        } else {
            run = 0;
        }
    }
    return (double)best;
""", op=">" if above else "<")
        return _simple(fn, body, ["row_deviations"], "n")
    return emit


def _mean_abs_change(fn: str, p: Mapping[str, Any], table_samples: int) -> CFeature:
    body = r"""    double total = 0.0;
    (void)w;
    if (n < 2) {
        return NAN;
    }
    for (int i = 0; i < n - 1; i++) {
        total += fabs(x[i + 1] - x[i]);
    }
    return total / (double)(n - 1);
"""
    return _simple(fn, body)


def _autocorr_mean(fn: str, p: Mapping[str, Any], table_samples: int) -> CFeature:
    body = template(r"""    const int last_lag = ${max_lag} < n - 1 ? ${max_lag} : n - 1;
    double total = 0.0;
    sv_row_deviations(x, n, w);
    for (int lag = 0; lag <= last_lag; lag++) {
        double products = 0.0;
        for (int i = 0; i < n - lag; i++) {
            products += w[i] * w[i + lag];
        }
        total += products / (double)(n - lag);
    }
    return total / (double)(last_lag + 1);
""", max_lag=_clamp_int(p["max_lag"]))
    return _simple(fn, body, ["row_deviations"], "n")


def _lagged(reversal: bool) -> Emitter:
    term = ("third * third * second - second * first * first" if reversal
            else "first * second * third")

    def emit(fn: str, p: Mapping[str, Any], table_samples: int) -> CFeature:
        lag = int(p["lag"])
        if 2 * lag >= INT_MAX:
            return _simple(fn, "    (void)x;\n    (void)n;\n    (void)w;\n"
                           "    return NAN; /* n <= 2 lag for every n */\n")
        body = template(r"""    const int lag = ${lag};
    double total = 0.0;
    int terms;
    (void)w;
    if (n <= 2 * lag) {
        return NAN;
    }
    terms = n - 2 * lag;
    for (int i = 0; i < terms; i++) {
        const double first = x[i], second = x[i + lag], third = x[i + 2 * lag];
        total += ${term};
    }
    return total / (double)terms;
""", lag=lag, term=term)
        return _simple(fn, body)
    return emit


def _corr_dim(fn: str, p: Mapping[str, Any], table_samples: int) -> CFeature:
    emb_dim, lag = int(p["emb_dim"]), int(p["lag"])
    span = (emb_dim - 1) * lag
    if span > INT_MAX - 2:
        return _simple(fn, "    (void)x;\n    (void)n;\n    (void)w;\n"
                       "    return NAN; /* fewer than 2 delay vectors for any n */\n")
    radii = p["radii"]
    powers = [float(v) for v in radii.powers()]
    n_radii = len(powers)
    # Cells of about a quarter of the smallest gap between squared radii: at most a step or two
    # from a cell's first bin to a distance's (any number of cells gives the same counts).
    gap_ratio = powers[-1] ** 2 / (powers[1] ** 2 - powers[0] ** 2)
    n_cells = int(min(4096.0, max(16.0, math.ceil(4.0 * gap_ratio))))
    tables = c_array("double", f"{fn}_powers", powers, c_double)
    body = template(r"""
    /* C(r) over the M = n - ${span} delay vectors, r_k = (${rmin} s) factor^k,
     * s = std(x, ddof=1) */
    const int m = n - ${span};
    double lowest, highest, smallest;
    double *radii, *bounds, *within, *log_radius, *log_sum, *keys;
    double pairs = 0.0, reach, per_cell;
    int *first;
    int fitted = 0;
    if (m < 2) {
        return NAN;
    }
    smallest = ${rmin} * sqrt(sv_np_var(x, n, 1, w));
    sv_min_max(x, n, &lowest, &highest);
    if (highest == lowest) {
        return NAN;
    }
    radii = w;
    bounds = radii + ${n_radii};
    within = bounds + ${n_radii} + 1;
    log_radius = within + ${n_radii};
    log_sum = log_radius + ${n_radii};
    keys = log_sum + ${n_radii};
    first = (int *)(keys + 2 * m);
    for (int k = 0; k < ${n_radii}; k++) {
        radii[k] = smallest * ${fn}_powers[k];
        bounds[k] = sv_squared_threshold(radii[k]);
        within[k] = 0.0;
    }
    bounds[${n_radii}] = INFINITY;
    reach = bounds[${n_radii} - 1];
    /* first[c]: the number of bounds in cells below c (cell(s) = min((int)(s * per_cell),
     * ${n_cells})). cell(b) < cell(s) implies b < s, so the bin of s, the first k with
     * s <= bounds[k], is at or after first[cell(s)]. */
    per_cell = (double)${n_cells} / reach;
    for (int c = 0; c < ${n_cells} + 2; c++) {
        first[c] = 0;
    }
    for (int k = 0; k < ${n_radii}; k++) {
        const int c = (int)(bounds[k] * per_cell);
        first[(c < ${n_cells} ? c : ${n_cells}) + 1] += 1;
    }
    for (int c = 1; c < ${n_cells} + 2; c++) {
        first[c] += first[c - 1];
    }
    /* Pairs i < j counted in the first bin k with |X_i - X_j|^2 <= bounds[k] (the squared
     * distance summed over e = 0..d-1 as Python does). Scanning the vectors by their first
     * coordinate, a pair whose first squared gap already exceeds the largest bound is beyond
     * every radius, and so is every later one. */
    for (int i = 0; i < m; i++) {
        keys[2 * i] = x[i];
        keys[2 * i + 1] = (double)i;
    }
    qsort(keys, (size_t)m, 2 * sizeof(double), sv_compare_first);
    for (int a = 0; a < m; a++) {
        const int ia = (int)keys[2 * a + 1];
        for (int b = a + 1; b < m; b++) {
            const double gap = keys[2 * b] - keys[2 * a];
            double squared = 0.0 + gap * gap;
            int ib, c, k;
            if (squared > reach) {
                break;
            }
            ib = (int)keys[2 * b + 1];
            for (int e = 1; e < ${emb_dim}; e++) {
                const double g = x[ib + e * ${lag}] - x[ia + e * ${lag}];
                squared += g * g;
            }
            if (squared > reach) {
                continue;
            }
            c = (int)(squared * per_cell);
            k = first[c < ${n_cells} ? c : ${n_cells}];
            while (squared > bounds[k]) {
                k++;
            }
            within[k] += 1.0;
        }
    }
    for (int k = 0; k < ${n_radii}; k++) {
        pairs += within[k];
        if (pairs > 0.0) {
            log_radius[fitted] = log(radii[k]);
            log_sum[fitted] = log(2.0 * pairs / ((double)m * ((double)m - 1.0)));
            fitted += 1;
        }
    }
    return sv_fit_slope(log_radius, log_sum, fitted);
""", span=span, rmin=c_double(radii.min), n_radii=n_radii, fn=fn, emb_dim=emb_dim, lag=lag,
        n_cells=n_cells)
    code = tables + f"static double {fn}(const double *x, int n, double *w)\n{{\n{body}}}\n"
    return CFeature(code, {"np_var", "min_max", "squared_threshold", "fit_slope"},
                     f"{5 * n_radii + 1} + 2 * n + {n_cells // 2 + 2}")


def _window_scan(p: Mapping[str, Any], declarations: str) -> str:
    """The start of a scan over the window sizes of ``p["windows"]`` (Hurst, DFA): the sizes
    into ``sizes``, the ``declarations`` (``lowest`` and ``highest`` among them), then NaN
    for fewer than two sizes or a constant series."""
    windows = p["windows"]
    return template(r"""
    const int count = sv_window_sizes(n, ${wmin}, ${max_fraction}, ${factor}, ${log_factor}, sizes);
    ${declarations}
    int fitted = 0;
    if (count < 2) {
        return NAN;
    }
    sv_min_max(x, n, &lowest, &highest);
    if (highest == lowest) {
        return NAN;
    }
""", wmin=int(windows.min), max_fraction=c_double(windows.max_fraction),
        factor=c_double(windows.factor), log_factor=c_double(math.log(windows.factor)),
        declarations=declarations)


def _hurst_rs(fn: str, p: Mapping[str, Any], table_samples: int) -> CFeature:
    windows = p["windows"]
    corrected = bool(p["corrected"])
    helpers = {"window_sizes", "min_max", "fit_slope", "all_equal"}
    tables = ""
    expected = "0.0"
    if corrected:
        sizes = [int(s) for s in windows.sizes(table_samples)]
        logs = np.log([advanced.expected_rescaled_range(s) for s in sizes]) if sizes else []
        tables = (c_array("int", f"{fn}_sizes", sizes, str)
                  + c_array("double", f"{fn}_log_expected", [float(v) for v in logs], c_double))
        helpers |= {"find", "expected_rs"}
        expected = (f"(table >= 0 ? {fn}_log_expected[table] "
                    f": sv_log_expected_rs(size, log_rs + (n + 1)))")
    lookup = (f"            const int table = sv_find({fn}_sizes, {len(sizes)}, size);\n"
              if corrected else "")
    body = template(r"""    double *sizes = w, *log_size = w + (n + 1), *log_rs = w + 2 * (n + 1);
${scan}    for (int j = 0; j < count; j++) {
        const int size = (int)sizes[j];
        double ratio_sum = 0.0;
        int ratios = 0;
        for (int start = 0; start < (n / size) * size; start += size) {
            const double *segment = x + start;
            double sum = 0.0, segment_mean, profile = 0.0, squares = 0.0, spread;
            double top = -INFINITY, bottom = INFINITY;
            if (sv_all_equal(segment, size)) {
                continue; /* R = 0 exactly (left out), whatever the rounding of the mean */
            }
            for (int k = 0; k < size; k++) {
                sum += segment[k];
            }
            segment_mean = sum / (double)size;
            for (int k = 0; k < size; k++) {
                const double d = segment[k] - segment_mean;
                profile += d;
                top = profile > top ? profile : top;
                bottom = profile < bottom ? profile : bottom;
                squares += d * d;
            }
            spread = sqrt(squares / (double)(size - ${ddof}));
            if (top != bottom && spread > 0.0) {
                ratio_sum += (top - bottom) / spread;
                ratios += 1;
            }
        }
        if (ratios > 0) {
${lookup}            log_size[fitted] = log((double)size);
            log_rs[fitted] = log(ratio_sum / (double)ratios) - ${expected};
            fitted += 1;
        }
    }
    slope = sv_fit_slope(log_size, log_rs, fitted);
    return ${result};
""", scan=_window_scan(p, "double lowest, highest, slope;"), ddof=1 if p["unbiased"] else 0,
        lookup=lookup, expected=expected,
        result="slope + 0.5" if corrected else "slope")
    code = tables + f"static double {fn}(const double *x, int n, double *w)\n{{\n{body}}}\n"
    return CFeature(code, helpers, "4 * (n + 1)")


def _dfa(fn: str, p: Mapping[str, Any], table_samples: int) -> CFeature:
    windows, order, overlap = p["windows"], int(p["order"]), bool(p["overlap"])
    terms = _clamp_int(order + 1)
    sizes = [int(s) for s in windows.sizes(table_samples) if s > terms]
    blocks = [advanced._detrending_bases((s,), order)[0] for s in sizes]
    starts = np.cumsum([0] + [b.size for b in blocks])[:-1].tolist()
    values = np.concatenate(blocks).tolist() if blocks else []
    # over equal samples x[s+1..s+n) the profile is a line, which a trend of order >= 1 fits
    line_check = ("" if terms < 2 else
                  "            if (sv_all_equal(x + start + 1, size - 1)) {\n"
                  "                continue; /* F(nu, n) = 0 exactly */\n"
                  "            }\n")
    tables = (c_array("int", f"{fn}_sizes", sizes, str)
              + c_array("int", f"{fn}_starts", [int(s) for s in starts], str)
              + c_array("double", f"{fn}_bases", values, c_double))
    body = template(r"""
    /* profile Y = cumsum(x - mean), detrended by degree-${order} polynomials per window */
    double *sizes = w, *log_size = w + (n + 1), *log_fluctuation = w + 2 * (n + 1);
    double *walk = w + 3 * (n + 1), *residual = walk + n, *computed = residual + n;
${scan}    for (int i = 0; i < n; i++) {
        total += x[i];
    }
    series_mean = total / (double)n;
    total = 0.0;
    for (int i = 0; i < n; i++) {
        total += x[i] - series_mean;
        walk[i] = total;
    }
    for (int j = 0; j < count; j++) {
        const int size = (int)sizes[j];
        const double *basis;
        int table, step, last_start, windows = 0;
        double squares_sum = 0.0;
        if (size <= ${terms}) {
            continue; /* the trend polynomial goes through every point: nothing fluctuates */
        }
        table = sv_find(${fn}_sizes, ${n_table}, size);
        if (table >= 0) {
            basis = ${fn}_bases + ${fn}_starts[table];
        } else {
            sv_polynomial_basis(size, ${terms}, computed);
            basis = computed;
        }
        step = ${overlap} ? size / 2 : size;
        last_start = ${overlap} ? n - size - 1 : n - size;
        for (int start = 0; start <= last_start; start += step) {
            const double offset = walk[start];
            double squares = 0.0;
            windows += 1;
${line_check}            for (int k = 0; k < size; k++) {
                residual[k] = walk[start + k] - offset;
            }
            sv_remove_projections(residual, basis, ${terms}, size);
            for (int k = 0; k < size; k++) {
                squares += residual[k] * residual[k];
            }
            squares_sum += squares / (double)size;
        }
        if (windows > 0) {
            const double fluctuation = sqrt(squares_sum / (double)windows);
            if (fluctuation > 0.0) {
                log_size[fitted] = log((double)size);
                log_fluctuation[fitted] = log(fluctuation);
                fitted += 1;
            }
        }
    }
    return sv_fit_slope(log_size, log_fluctuation, fitted);
""", scan=_window_scan(p, "double lowest, highest, total = 0.0, series_mean;"), order=order,
        terms=terms, fn=fn, n_table=len(sizes),
        overlap=1 if overlap else 0, line_check=line_check)
    code = tables + f"static double {fn}(const double *x, int n, double *w)\n{{\n{body}}}\n"
    work = f"3 * (n + 1) + 2 * n + n * ({terms}u < n ? {terms}u : n)"
    helpers = {"window_sizes", "min_max", "fit_slope", "find", "polynomial_basis",
               "remove_projections"} | ({"all_equal"} if line_check else set())
    return CFeature(code, helpers, work)


EMITTERS: dict[str, Emitter] = {
    "mean": _mean,
    "variance": _variance,
    "skewness": _skewness,
    "kurtosis": _kurtosis,
    "minimum": _extremum("lowest"),
    "maximum": _extremum("highest"),
    "quantile": _quantile,
    "length": _length,
    "peaks": _peaks,
    "mean_crossings": _mean_crossings,
    "longest_run_above_mean": _longest_run(True),
    "longest_run_below_mean": _longest_run(False),
    "mean_abs_change": _mean_abs_change,
    "autocorr_mean": _autocorr_mean,
    "tra": _lagged(True),
    "c3": _lagged(False),
    "corr_dim": _corr_dim,
    "hurst_rs": _hurst_rs,
    "dfa": _dfa,
}


def supported_features() -> list[str]:
    """Names of the registry features the C export can generate (all of them)."""
    return [name for name in available_features() if name in EMITTERS]


def validated(feature: BoundFeature) -> BoundFeature:
    """``feature`` re-validated against the registry (``registry.registered``);
    ``ValueError`` for a feature with no emitter, a custom function under a registry name, or
    a bad parameter."""
    if feature.name not in EMITTERS:
        raise ValueError(f"feature {feature.name!r} has no C export; supported features: "
                         f"{', '.join(supported_features())}")
    return registered(feature)


def feature_code(fn: str, feature: BoundFeature, table_samples: int) -> CFeature:
    """The C of the :func:`validated` ``feature`` as function ``fn``, after a comment
    describing it; tables for series of up to ``table_samples`` samples."""
    part = EMITTERS[feature.name](fn, feature.params, table_samples)
    part.code = f"/* {describe(feature)} */\n" + part.code
    return part
