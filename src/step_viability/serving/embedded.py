"""Embedded C export of a :class:`~step_viability.serving.classifier.StepClassifier`.

:func:`c_sources` turns a served classifier into self-contained C99 for the robot's controller:

* ``<name>.h``: the API. ``sv_answer_work(series, n, work, &answer)`` answers for one step as
  :meth:`StepClassifier.answer` does: the domain first (``serving.domain``: the physical bounds
  on the samples, then the training envelope of the features; ``answer.in_domain`` 0 and
  ``answer.bound``, ``answer.value`` name the first bound broken, ``p_stable`` 0), then

      p_stable = (1/T) Σ_t v_t(leaf_t(x)),   x_c = feature_c(series[s_c][0..n))

  where ``leaf_t`` goes left iff ``(double)(float)x[feature] <= threshold`` (scikit-learn's
  float32 cast, the comparison promoted to double as numpy/numba do); it returns
  ``answer.stable``, 1 only in the domain with ``p_stable > threshold``. Undefined
  (``in_domain`` -1, ``p_stable`` NaN) when ``n < min_samples``, a series the step needs is
  NULL or has a non-finite sample, or a feature is undefined (a constant series, say): the
  cases the Python classifier refuses. ``sv_p_stable`` is that ``p_stable``; ``sv_is_stable``
  is 1 (stable), 0 (not, or out of the domain) or -1 (undefined).
* ``<name>.c``: one function per distinct (feature, parameters) the classifier uses, parameters
  baked in as constants, the domain's bounds and the forest as ``static const`` arrays.
* ``harness.c``: a ``main`` reading steps from stdin (format below) and printing one line per
  step: ``p_stable label in_domain bound value`` (``%.17g %d %d %d %.17g``), or with
  ``--features`` the column values, with ``--time R`` also the mean time of ``sv_p_stable`` per
  step on stderr, ``--columns`` the names.
* ``Makefile``: ``cc -std=c99 -O2 -ffp-contract=off harness.c <name>.c -lm``.

Harness input: whitespace-separated numbers, first the number of steps, then per step its length
``N`` followed by the ``n_series * N`` samples, series-major in ``classifier.series`` order.
``serving.harness`` compiles and runs it, writing the samples with ``repr`` (shortest round
trip), so the C side reads exactly the doubles Python holds.

Fidelity: the C code follows the numba/numpy implementations operation by operation (numpy's
pairwise summation for ``mean``/``variance``/``std``, the same loop order elsewhere, the same
``floor(min·factor^i)`` window sizes with ``pow`` and ``log``, the same squared-radius
thresholds and pair counts for ``corr_dim``), so most features agree bit for bit; those numba
compiles with ``fastmath={"reassoc", "contract"}`` (``mean_abs_change``, ``autocorr_mean``,
``hurst_rs``, ``dfa``) and numpy's ``m₂**1.5`` (SIMD ``pow``) agree to rounding (~1e-15
relative). DFA's orthonormal detrending bases and the Anis–Lloyd–Peters ``log E[R/S]_n`` are
baked in as tables, computed by the Python code itself, for every window size a series of up to
``table_samples`` samples can use; longer series compute them at run time (a Stieltjes
orthonormalisation and C's ``lgamma``), which agrees to rounding. Do not compile with
``-ffast-math``: the generated code refuses to.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from fractions import Fraction
from pathlib import Path
from string import Template
from typing import Any

import numpy as np
import numpy.typing as npt

from step_viability.features import advanced
from step_viability.features.registry import FEATURES, BoundFeature, bind_feature
from step_viability.serving.classifier import StepClassifier
from step_viability.serving.forest import FlatForest

FloatArray = npt.NDArray[np.float64]

DEFAULT_TABLE_SAMPLES = 1024
HARNESS = "harness"
INT_MAX = 2**31 - 1
"""Flags every build needs: ISO C99, and no fused multiply-add (numba does not contract)."""

_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


# --------------------------------------------------------------------------------------------
# C helpers, emitted only when a feature needs them (dependencies first).

_HELPERS: dict[str, tuple[tuple[str, ...], str]] = {
    "np_sum": ((), r"""
/* numpy's float64 add.reduce over a contiguous row: pairwise summation (blocks of < 8 summed in
 * turn, blocks of <= 128 with 8 accumulators, longer ones split in two at a multiple of 8),
 * starting from the identity 0.0. */
static double sv_pairwise(const double *a, int n)
{
    if (n < 8) {
        double res = 0.0;
        for (int i = 0; i < n; i++) {
            res += a[i];
        }
        return res;
    }
    if (n <= 128) {
        double r[8];
        double res;
        int i;
        for (int j = 0; j < 8; j++) {
            r[j] = a[j];
        }
        for (i = 8; i < n - (n % 8); i += 8) {
            for (int j = 0; j < 8; j++) {
                r[j] += a[i + j];
            }
        }
        res = ((r[0] + r[1]) + (r[2] + r[3])) + ((r[4] + r[5]) + (r[6] + r[7]));
        for (; i < n; i++) {
            res += a[i];
        }
        return res;
    } else {
        int half = n / 2;
        half -= half % 8;
        return sv_pairwise(a, half) + sv_pairwise(a + half, n - half);
    }
}

static double sv_np_sum(const double *a, int n)
{
    return 0.0 + sv_pairwise(a, n);
}
"""),
    "np_var": (("np_sum",), r"""
/* np.var(x, ddof=ddof): μ = sum(x)/n, then sum((x - μ)²) / (n - ddof); w holds n doubles. */
static double sv_np_var(const double *x, int n, int ddof, double *w)
{
    const double mean = sv_np_sum(x, n) / (double)n;
    for (int i = 0; i < n; i++) {
        const double d = x[i] - mean;
        w[i] = d * d;
    }
    return sv_np_sum(w, n) / (double)(n - ddof);
}
"""),
    "row_deviations": ((), r"""
/* _common.row_deviations: out = (x_i - x_1) - mean(x - x_1). */
static void sv_row_deviations(const double *x, int n, double *out)
{
    const double first = x[0];
    double total = 0.0;
    double mean;
    for (int i = 0; i < n; i++) {
        total += x[i] - first;
    }
    mean = total / (double)n;
    for (int i = 0; i < n; i++) {
        out[i] = (x[i] - first) - mean;
    }
}
"""),
    "fit_slope": ((), r"""
/* _common.fit_slope: least-squares slope of ys on xs; NaN for < 2 points or sxx = 0. */
static double sv_fit_slope(const double *xs, const double *ys, int count)
{
    double mean_x = 0.0, mean_y = 0.0, sxx = 0.0, sxy = 0.0;
    if (count < 2) {
        return NAN;
    }
    for (int i = 0; i < count; i++) {
        mean_x += xs[i];
        mean_y += ys[i];
    }
    mean_x /= (double)count;
    mean_y /= (double)count;
    for (int i = 0; i < count; i++) {
        sxx += (xs[i] - mean_x) * (xs[i] - mean_x);
        sxy += (xs[i] - mean_x) * (ys[i] - mean_y);
    }
    if (sxx == 0.0) {
        return NAN;
    }
    return sxy / sxx;
}
"""),
    "min_max": ((), r"""
static void sv_min_max(const double *x, int n, double *lowest, double *highest)
{
    double lo = x[0], hi = x[0];
    for (int i = 1; i < n; i++) {
        if (x[i] < lo) {
            lo = x[i];
        }
        if (x[i] > hi) {
            hi = x[i];
        }
    }
    *lowest = lo;
    *highest = hi;
}
"""),
    "all_equal": ((), r"""
/* advanced._all_equal: whether x[1..n) all equal x[0] (a window of equal samples, whose
 * deviations from a floating-point mean need not be 0). */
static int sv_all_equal(const double *x, int n)
{
    for (int i = 1; i < n; i++) {
        if (x[i] != x[0]) {
            return 0;
        }
    }
    return 1;
}
"""),
    "window_sizes": ((), r"""
/* LogSpacedWindows.sizes(n): n_0 = min, then the distinct floor(min * factor^i) for
 * i = 0 .. floor(log(max_fraction n / min) / log(factor)); none when max_fraction n <= min.
 * Writes them to sizes (at most n + 1) and returns their count. */
static int sv_window_sizes(int n, int smallest, double max_fraction, double factor,
                           double log_factor, double *sizes)
{
    const double largest = max_fraction * (double)n;
    double steps;
    int count = 1;
    if (largest <= (double)smallest) {
        return 0;
    }
    steps = floor(log(largest / (double)smallest) / log_factor);
    sizes[0] = (double)smallest;
    for (double i = 0.0; i <= steps; i += 1.0) {
        const double size = floor((double)smallest * pow(factor, i));
        if (size > sizes[count - 1]) {
            sizes[count++] = size;
        }
    }
    return count;
}
"""),
    "find": ((), r"""
/* Index of value in the ascending table[0..count), -1 when absent. */
static int sv_find(const int *table, int count, int value)
{
    int lo = 0, hi = count - 1;
    while (lo <= hi) {
        const int mid = lo + (hi - lo) / 2;
        if (table[mid] == value) {
            return mid;
        }
        if (table[mid] < value) {
            lo = mid + 1;
        } else {
            hi = mid - 1;
        }
    }
    return -1;
}
"""),
    "select": ((), r"""
/* Hoare's selection: reorders a so that a[k] is the k-th smallest (0-based), a[0..k) <= a[k]
 * and a(k..n) >= a[k]; returns a[k]. */
static double sv_select(double *a, int n, int k)
{
    int lo = 0, hi = n - 1;
    while (hi > lo) {
        const int mid = lo + (hi - lo) / 2;
        double pivot, swap;
        int i = lo, j = hi;
        if (a[mid] < a[lo]) {
            swap = a[mid]; a[mid] = a[lo]; a[lo] = swap;
        }
        if (a[hi] < a[lo]) {
            swap = a[hi]; a[hi] = a[lo]; a[lo] = swap;
        }
        if (a[hi] < a[mid]) {
            swap = a[hi]; a[hi] = a[mid]; a[mid] = swap;
        }
        pivot = a[mid];
        while (i <= j) {
            while (a[i] < pivot) {
                i++;
            }
            while (a[j] > pivot) {
                j--;
            }
            if (i <= j) {
                swap = a[i]; a[i] = a[j]; a[j] = swap;
                i++;
                j--;
            }
        }
        if (k <= j) {
            hi = j;
        } else if (k >= i) {
            lo = i;
        } else {
            break;
        }
    }
    return a[k];
}
"""),
    "mul_div": ((), r"""
/* floor(a m / d) and its remainder, exactly, for a <= d < 2^63 and 0 <= m < 2^32. */
static uint64_t sv_mul_div(uint64_t a, uint64_t m, uint64_t d, uint64_t *remainder)
{
    uint64_t quotient = 0, rem = 0;
    for (int bit = 31; bit >= 0; bit--) {
        quotient <<= 1;
        rem <<= 1;
        if (rem >= d) {
            rem -= d;
            quotient += 1;
        }
        if ((m >> bit) & 1u) {
            rem += a;
            if (rem >= d) {
                rem -= d;
                quotient += 1;
            }
        }
    }
    *remainder = rem;
    return quotient;
}
"""),
    "ratio": ((), r"""
/* r / d correctly rounded (Python's int / int), for 0 < r < d < 2^63. */
static double sv_ratio(uint64_t r, uint64_t d)
{
    uint64_t mantissa = 0;
    int exponent = 0, round_bit, sticky;
    if (d <= (UINT64_C(1) << 53)) {
        return (double)r / (double)d;
    }
    while (2 * r < d) {
        r *= 2;
        exponent++;
    }
    for (int i = 0; i < 53; i++) {
        r *= 2;
        mantissa *= 2;
        if (r >= d) {
            r -= d;
            mantissa += 1;
        }
        exponent++;
    }
    r *= 2;
    round_bit = r >= d;
    if (round_bit) {
        r -= d;
    }
    sticky = r != 0;
    if (round_bit && (sticky || (mantissa & 1u))) {
        mantissa += 1;
    }
    return ldexp((double)mantissa, -exponent);
}
"""),
    "squared_threshold": ((), r"""
/* advanced._squared_thresholds: the largest s with fl(sqrt(s)) <= r, so that s <= t exactly when
 * sqrt(s) <= r in floating point. */
static double sv_squared_threshold(double radius)
{
    double t = radius * radius;
    while (sqrt(t) > radius) {
        t = nextafter(t, 0.0);
    }
    while (sqrt(nextafter(t, INFINITY)) <= radius) {
        t = nextafter(t, INFINITY);
    }
    return t;
}

static int sv_compare_first(const void *a, const void *b)
{
    const double x = *(const double *)a, y = *(const double *)b;
    return (x > y) - (x < y);
}
"""),
    "remove_projections": ((), r"""
/* v -= (q_b . v) q_b for the rows q_0 .. q_{count-1} of basis (size doubles each), in turn. */
static void sv_remove_projections(double *v, const double *basis, int count, int size)
{
    for (int b = 0; b < count; b++) {
        const double *q = basis + (size_t)b * (size_t)size;
        double dot = 0.0;
        for (int k = 0; k < size; k++) {
            dot += q[k] * v[k];
        }
        for (int k = 0; k < size; k++) {
            v[k] -= dot * q[k];
        }
    }
}
"""),
    "polynomial_basis": (("remove_projections",), r"""
/* Orthonormal basis (one row per degree) of the polynomials of degree < terms on
 * np.linspace(-1, 1, size), for size > terms: q_0 = 1/sqrt(size), q_c = t q_{c-1}
 * orthogonalised twice against q_0..q_{c-1} and normalised (Stieltjes). It spans what
 * numpy.linalg.qr(np.vander(t, terms, increasing=True)) spans: the DFA residuals agree with
 * Python's to rounding. Used for window sizes beyond the baked tables. */
static void sv_polynomial_basis(int size, int terms, double *basis)
{
    const double step = 2.0 / (double)(size - 1);
    for (int k = 0; k < size; k++) {
        basis[k] = 1.0 / sqrt((double)size);
    }
    for (int c = 1; c < terms; c++) {
        double *v = basis + (size_t)c * (size_t)size;
        const double *previous = v - size;
        double norm = 0.0;
        for (int k = 0; k < size; k++) {
            const double t = k == size - 1 ? 1.0 : (double)k * step + -1.0;
            v[k] = t * previous[k];
        }
        sv_remove_projections(v, basis, c, size);
        sv_remove_projections(v, basis, c, size);
        for (int k = 0; k < size; k++) {
            norm += v[k] * v[k];
        }
        norm = sqrt(norm);
        for (int k = 0; k < size; k++) {
            v[k] /= norm;
        }
    }
}
"""),
    "expected_rs": (("np_sum",), r"""
/* log of advanced.expected_rescaled_range(n) (Anis-Lloyd-Peters):
 * log(((n - 1/2)/n) Γ((n-1)/2) / (sqrt(π) Γ(n/2)) Σ_{i=1}^{n-1} sqrt((n-i)/i)); w holds n
 * doubles. Used for window sizes beyond the baked tables (C's lgamma, not CPython's). */
static double sv_log_expected_rs(int size, double *w)
{
    const double gamma_ratio =
        exp(lgamma((double)(size - 1) / 2.0) - lgamma((double)size / 2.0)) / 1.7724538509055159;
    for (int i = 1; i < size; i++) {
        w[i - 1] = sqrt((double)(size - i) / (double)i);
    }
    return log(((double)size - 0.5) / (double)size * gamma_ratio * sv_np_sum(w, size - 1));
}
"""),
}


def helpers_with_dependencies(helpers: set[str],
                              table: Mapping[str, tuple[tuple[str, ...], str]] | None = None
                              ) -> set[str]:
    """``helpers`` and every C helper they depend on, at any depth (``table``: the helpers'
    dependencies and code, ``_HELPERS`` by default)."""
    table = _HELPERS if table is None else table
    needed: set[str] = set()
    pending = list(helpers)
    while pending:
        helper = pending.pop()
        if helper not in needed:
            needed.add(helper)
            pending.extend(table[helper][0])
    return needed


# --------------------------------------------------------------------------------------------
# Literals


def _double(value: float) -> str:
    """A C double literal that reads back as exactly ``value``."""
    value = float(value)
    if math.isnan(value):
        return "NAN"
    if math.isinf(value):
        return "INFINITY" if value > 0 else "(-INFINITY)"
    return repr(value)


def _array(ctype: str, name: str, values: Sequence[Any], fmt: Callable[[Any], str]) -> str:
    """``static const ctype name[count] = {...};`` (one placeholder element when empty)."""
    items = [fmt(v) for v in values] or ["0"]
    lines, line = [], "   "
    for item in items:
        if len(line) + len(item) + 2 > 99:
            lines.append(line.rstrip())
            line = "   "
        line += f" {item},"
    lines.append(line.rstrip())
    body = "\n".join(lines)
    return f"static const {ctype} {name}[{len(items)}] = {{\n{body}\n}};\n"


def _int_type(lowest: int, highest: int) -> str:
    for bits in (8, 16, 32):
        if -(2 ** (bits - 1)) <= lowest and highest < 2 ** (bits - 1):
            return f"int{bits}_t"
    raise ValueError(f"index {highest} does not fit in 32 bits")


def _clamp_int(value: int, highest: int = INT_MAX) -> int:
    return min(int(value), highest)


def _describe(feature: BoundFeature) -> str:
    params = ", ".join(f"{key}={value!r}" for key, value in feature.params.items())
    return f"{feature.name}({params})".replace("*/", "* /")


# --------------------------------------------------------------------------------------------
# Feature code


@dataclass
class _CFeature:
    """The C of one feature: its definitions (tables and ``static double fn(x, n, w)``), the
    helpers it calls, and the doubles of workspace it needs as a C expression in ``n``."""

    code: str
    helpers: set[str] = field(default_factory=set)
    work: str = "0"


def _template(text: str, **values: Any) -> str:
    """``text`` (a leading newline dropped) with ``${name}`` replaced by ``values``."""
    return Template(text.removeprefix("\n")).substitute({k: str(v) for k, v in values.items()})


def _simple(fn: str, body: str, helpers: Sequence[str] = (), work: str = "0") -> _CFeature:
    code = f"static double {fn}(const double *x, int n, double *w)\n{{\n{body}}}\n"
    return _CFeature(code, set(helpers), work)


def _mean(fn: str, p: Mapping[str, Any], table_samples: int) -> _CFeature:
    return _simple(fn, "    (void)w;\n    return sv_np_sum(x, n) / (double)n;\n", ["np_sum"])


def _variance(fn: str, p: Mapping[str, Any], table_samples: int) -> _CFeature:
    return _simple(fn, "    return sv_np_var(x, n, 0, w);\n", ["np_var"], "n")


def _moments(power: int) -> str:
    factor = "value" if power == 3 else "square"
    return _template(r"""    double squares = 0.0, powers = 0.0, m2, mp;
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


def _skewness(fn: str, p: Mapping[str, Any], table_samples: int) -> _CFeature:
    body = _moments(3) + "    {\n        const double denominator = pow(m2, 1.5);\n"
    body += "        const double g1 = denominator != 0.0 ? mp / denominator : NAN;\n"
    if p["bias_corrected"]:
        body += ("        if (n < 3) {\n            return NAN;\n        }\n"
                 "        return g1 * (sqrt((double)n * ((double)n - 1.0)) / ((double)n - 2.0));"
                 "\n")
    else:
        body += "        return g1;\n"
    body += "    }\n"
    return _simple(fn, body, ["row_deviations"], "n")


def _kurtosis(fn: str, p: Mapping[str, Any], table_samples: int) -> _CFeature:
    body = _moments(4) + "    {\n        const double denominator = m2 * m2;\n"
    body += "        const double beta2 = denominator != 0.0 ? mp / denominator : NAN;\n"
    if p["bias_corrected"]:
        body += ("        double g2;\n        if (n < 4) {\n            return NAN;\n        }\n"
                 "        g2 = (((double)n + 1.0) * (beta2 - 3.0) + 6.0) * ((double)n - 1.0)\n"
                 "             / (((double)n - 2.0) * ((double)n - 3.0));\n")
        body += "        return g2;\n" if p["excess"] else "        return g2 + 3.0;\n"
    else:
        body += "        return beta2 - 3.0;\n" if p["excess"] else "        return beta2;\n"
    body += "    }\n"
    return _simple(fn, body, ["row_deviations"], "n")


def _extremum(which: str) -> Callable[[str, Mapping[str, Any], int], _CFeature]:
    def emit(fn: str, p: Mapping[str, Any], table_samples: int) -> _CFeature:
        body = ("    double lowest, highest;\n    (void)w;\n"
                "    sv_min_max(x, n, &lowest, &highest);\n"
                f"    return {which};\n")
        return _simple(fn, body, ["min_max"])
    return emit


def _quantile(fn: str, p: Mapping[str, Any], table_samples: int) -> _CFeature:
    q = Fraction(repr(p["q"]))
    if q.denominator >= 2**63:
        raise ValueError(
            f"quantile q={p['q']!r}: its decimal form {q.numerator}/{q.denominator} needs a "
            "denominator below 2^63 for the C export's exact q(N-1) (round q to at most 18 "
            "decimal places)")
    interpolate = "return lo + sv_ratio(rem, den) * (hi - lo);" if p["method"] == "linear" \
        else "return hi;"
    body = _template(r"""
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


def _length(fn: str, p: Mapping[str, Any], table_samples: int) -> _CFeature:
    return _simple(fn, "    (void)x;\n    (void)w;\n    return (double)n;\n")


def _peaks(fn: str, p: Mapping[str, Any], table_samples: int) -> _CFeature:
    body = _template(r"""    const int support = ${support};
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


def _mean_crossings(fn: str, p: Mapping[str, Any], table_samples: int) -> _CFeature:
    test = ("(w[i] > 0.0 && w[i + 1] < 0.0) || (w[i] < 0.0 && w[i + 1] > 0.0)"
            if p["ties"] == "strict" else "(w[i] > 0.0) != (w[i + 1] > 0.0)")
    body = _template(r"""    int count = 0;
    sv_row_deviations(x, n, w);
    for (int i = 0; i < n - 1; i++) {
        count += ${test};
    }
    return (double)count;
""", test=test)
    return _simple(fn, body, ["row_deviations"], "n")


def _longest_run(above: bool) -> Callable[[str, Mapping[str, Any], int], _CFeature]:
    def emit(fn: str, p: Mapping[str, Any], table_samples: int) -> _CFeature:
        body = _template(r"""    int run = 0, best = 0;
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


def _mean_abs_change(fn: str, p: Mapping[str, Any], table_samples: int) -> _CFeature:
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


def _autocorr_mean(fn: str, p: Mapping[str, Any], table_samples: int) -> _CFeature:
    body = _template(r"""    const int last_lag = ${max_lag} < n - 1 ? ${max_lag} : n - 1;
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


def _lagged(reversal: bool) -> Callable[[str, Mapping[str, Any], int], _CFeature]:
    term = ("third * third * second - second * first * first" if reversal
            else "first * second * third")

    def emit(fn: str, p: Mapping[str, Any], table_samples: int) -> _CFeature:
        lag = int(p["lag"])
        if 2 * lag >= INT_MAX:
            return _simple(fn, "    (void)x;\n    (void)n;\n    (void)w;\n"
                           "    return NAN; /* n <= 2 lag for every n */\n")
        body = _template(r"""    const int lag = ${lag};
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


def _corr_dim(fn: str, p: Mapping[str, Any], table_samples: int) -> _CFeature:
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
    tables = _array("double", f"{fn}_powers", powers, _double)
    body = _template(r"""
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
""", span=span, rmin=_double(radii.min), n_radii=n_radii, fn=fn, emb_dim=emb_dim, lag=lag,
        n_cells=n_cells)
    code = tables + f"static double {fn}(const double *x, int n, double *w)\n{{\n{body}}}\n"
    return _CFeature(code, {"np_var", "min_max", "squared_threshold", "fit_slope"},
                     f"{5 * n_radii + 1} + 2 * n + {n_cells // 2 + 2}")


def _windows(p: Mapping[str, Any]) -> dict[str, str]:
    windows = p["windows"]
    return {"wmin": str(int(windows.min)), "max_fraction": _double(windows.max_fraction),
            "factor": _double(windows.factor),
            "log_factor": _double(math.log(windows.factor))}


def _hurst_rs(fn: str, p: Mapping[str, Any], table_samples: int) -> _CFeature:
    windows = p["windows"]
    corrected = bool(p["corrected"])
    helpers = {"window_sizes", "min_max", "fit_slope", "all_equal"}
    tables = ""
    expected = "0.0"
    if corrected:
        sizes = [int(s) for s in windows.sizes(table_samples)]
        logs = np.log([advanced.expected_rescaled_range(s) for s in sizes]) if sizes else []
        tables = (_array("int", f"{fn}_sizes", sizes, str)
                  + _array("double", f"{fn}_log_expected", [float(v) for v in logs], _double))
        helpers |= {"find", "expected_rs"}
        expected = (f"(table >= 0 ? {fn}_log_expected[table] "
                    f": sv_log_expected_rs(size, log_rs + (n + 1)))")
    lookup = (f"            const int table = sv_find({fn}_sizes, {len(sizes)}, size);\n"
              if corrected else "")
    body = _template(r"""    double *sizes = w, *log_size = w + (n + 1), *log_rs = w + 2 * (n + 1);
    const int count = sv_window_sizes(n, ${wmin}, ${max_fraction}, ${factor}, ${log_factor}, sizes);
    double lowest, highest, slope;
    int fitted = 0;
    if (count < 2) {
        return NAN;
    }
    sv_min_max(x, n, &lowest, &highest);
    if (highest == lowest) {
        return NAN;
    }
    for (int j = 0; j < count; j++) {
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
""", **_windows(p), ddof=1 if p["unbiased"] else 0, lookup=lookup, expected=expected,
        result="slope + 0.5" if corrected else "slope")
    code = tables + f"static double {fn}(const double *x, int n, double *w)\n{{\n{body}}}\n"
    return _CFeature(code, helpers, "4 * (n + 1)")


def _dfa(fn: str, p: Mapping[str, Any], table_samples: int) -> _CFeature:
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
    tables = (_array("int", f"{fn}_sizes", sizes, str)
              + _array("int", f"{fn}_starts", [int(s) for s in starts], str)
              + _array("double", f"{fn}_bases", values, _double))
    body = _template(r"""
    /* profile Y = cumsum(x - mean), detrended by degree-${order} polynomials per window */
    double *sizes = w, *log_size = w + (n + 1), *log_fluctuation = w + 2 * (n + 1);
    double *walk = w + 3 * (n + 1), *residual = walk + n, *computed = residual + n;
    const int count = sv_window_sizes(n, ${wmin}, ${max_fraction}, ${factor}, ${log_factor}, sizes);
    double lowest, highest, total = 0.0, series_mean;
    int fitted = 0;
    if (count < 2) {
        return NAN;
    }
    sv_min_max(x, n, &lowest, &highest);
    if (highest == lowest) {
        return NAN;
    }
    for (int i = 0; i < n; i++) {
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
""", **_windows(p), order=order, terms=terms, fn=fn, n_table=len(sizes),
        overlap=1 if overlap else 0, line_check=line_check)
    code = tables + f"static double {fn}(const double *x, int n, double *w)\n{{\n{body}}}\n"
    work = f"3 * (n + 1) + 2 * n + n * ({terms}u < n ? {terms}u : n)"
    helpers = {"window_sizes", "min_max", "fit_slope", "find", "polynomial_basis",
               "remove_projections"} | ({"all_equal"} if line_check else set())
    return _CFeature(code, helpers, work)


_EMITTERS: dict[str, Callable[[str, Mapping[str, Any], int], _CFeature]] = {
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
    return sorted(_EMITTERS)


def _validated(feature: BoundFeature) -> BoundFeature:
    """``feature`` re-validated against the registry; ``ValueError`` for an unknown feature, a
    custom function under a registry name, or a bad parameter."""
    if feature.name not in _EMITTERS or feature.name not in FEATURES:
        raise ValueError(f"feature {feature.name!r} has no C export; supported features: "
                         f"{', '.join(supported_features())}")
    if feature.function is not FEATURES[feature.name].function:
        raise ValueError(f"feature {feature.name!r} is bound to {feature.function!r}, not the "
                         "registry's function: only registry features can be exported")
    bound = bind_feature(feature.name, dict(feature.params))
    if dict(bound.params) != dict(feature.params):
        raise ValueError(f"feature {feature.name!r}: parameters {dict(feature.params)} are not "
                         f"the validated {dict(bound.params)}")
    return bound


# --------------------------------------------------------------------------------------------
# Files


def _banner(classifier: StepClassifier, prefix: str) -> str:
    """The comment every generated file starts with: generated, from which columns, threshold."""
    forest = classifier.forest
    lines = [
        "Generated by step_viability.serving.embedded (c_sources): do not edit.",
        f"Classifier: {len(classifier.columns)} columns of series "
        f"{', '.join(classifier.series)}; {forest.n_trees} trees, {forest.n_nodes} nodes.",
        f"Decision: stable iff in the domain and p_stable > threshold = "
        f"{classifier.threshold!r}; min_samples = {classifier.min_samples}.",
        f"Domain: {len(classifier.domain.bound_names())} bounds (sv_bound_names): physical "
        f"bounds on series {', '.join(b.series for b in classifier.domain.bounds) or 'none'}"
        f"{''.join(f', reach of ({r.x}, {r.y})' for r in classifier.domain.reaches)}; the "
        f"training envelope of every column (margin {classifier.domain.envelope.margin!r}).",
        "Columns (forest inputs, in order):",
        *(f"  {i}: {c.column} = {_describe(c.feature)} on {classifier.series[c.series_index]}"
          for i, c in enumerate(classifier.column_features())),
    ]
    if prefix == "#":
        return "".join(f"# {line}\n" for line in lines)
    return "/*\n" + "".join(f" * {line}\n" for line in lines) + " */\n"


def _header(classifier: StepClassifier, name: str) -> str:
    guard = f"{name.upper()}_H"
    return _banner(classifier, "/*") + _template(r"""#ifndef ${guard}
#define ${guard}

#include <stddef.h>

#define SV_N_SERIES ${n_series}
#define SV_N_COLUMNS ${n_columns}
#define SV_MIN_SAMPLES ${min_samples}
#define SV_THRESHOLD ${threshold}
#define SV_N_BOUNDS ${n_bounds}

/* Series names in input order, and the forest's input columns. */
extern const char *const sv_series_names[SV_N_SERIES];
extern const char *const sv_column_names[SV_N_COLUMNS];

/* The domain (step_viability.serving.domain; constants in the .c file): bound b is
 * sv_bound_names[b], checked in that order: the physical bounds on every sample of a series
 * (lower then upper end), the swing foot's reach, then the training envelope of every column
 * (lower then upper end). */
extern const char *const sv_bound_names[SV_N_BOUNDS];

/* The answer for one step (step_viability.serving.classifier.Answer). */
typedef struct {
    int stable;      /* 1: in the domain and p_stable > SV_THRESHOLD; 0 otherwise */
    int in_domain;   /* 1 in the domain; 0 out of it (bound, value); -1 undefined: fewer than
                      * SV_MIN_SAMPLES samples, a series it needs NULL or with a non-finite
                      * sample, or an undefined feature (a request Python refuses) */
    int bound;       /* the first bound broken, an index into sv_bound_names; -1 if none */
    double value;    /* what broke it: a series' min or max sample, the swing foot's largest
                      * distance from the stance foot, a feature; NaN if none */
    double p_stable; /* the forest's P(stable) in the domain, 0 out of it, NaN if undefined */
} sv_answer;

/* Doubles of workspace sv_features and sv_p_stable_work need for series of n_samples. */
size_t sv_work_size(int n_samples);

/* The forest's inputs: features[c] = feature_c(series[s_c][0..n_samples)), NaN where the feature
 * is undefined (see each feature's docstring in step_viability.features) or its series has a
 * non-finite sample. series[s] are the SV_N_SERIES series in sv_series_names order (a series no
 * column uses may be NULL); work holds sv_work_size(n_samples) doubles. Returns the number of
 * non-finite features. */
int sv_features(const double *const series[], int n_samples, double *features, double *work);

/* p_stable = (1/T) sum_t v_t(leaf_t(features)), leaf_t following
 * (double)(float)features[f] <= threshold to the left, as scikit-learn does. */
double sv_forest(const double *features);

/* Fill *answer for a step (series as for sv_features); returns answer->stable. */
int sv_answer_work(const double *const series[], int n_samples, double *work,
                   sv_answer *answer);

/* sv_answer_work with a workspace from malloc (undefined if the allocation fails). */
int sv_answer_step(const double *const series[], int n_samples, sv_answer *answer);

/* The answer's p_stable: the forest's in the domain, 0 out of it, NaN if undefined. */
double sv_p_stable_work(const double *const series[], int n_samples, double *work);

/* sv_p_stable_work with a workspace from malloc (NaN if the allocation fails). */
double sv_p_stable(const double *const series[], int n_samples);

/* 1 if p_stable > SV_THRESHOLD, 0 if not (also out of the domain), -1 if p_stable is NaN. */
int sv_label(double p_stable);

/* sv_label(sv_p_stable(series, n_samples)). */
int sv_is_stable(const double *const series[], int n_samples);

#endif
""", guard=guard, n_series=len(classifier.series), n_columns=len(classifier.columns),
        min_samples=int(classifier.min_samples), threshold=_double(classifier.threshold),
        n_bounds=len(classifier.domain.bound_names()))


def _forest_arrays(forest: FlatForest) -> str:
    leaf_feature = int(forest.feature.min(initial=-1))
    feature_type = _int_type(leaf_feature, int(forest.feature.max(initial=0)))
    node_type = _int_type(-1, max(forest.n_nodes, 1))
    return (
        f"#define SV_N_TREES {forest.n_trees}\n"
        + _array(feature_type, "sv_node_feature", forest.feature.tolist(), str)
        + _array("double", "sv_node_threshold", forest.threshold.tolist(), _double)
        + _array(node_type, "sv_node_left", forest.left.tolist(), str)
        + _array(node_type, "sv_node_right", forest.right.tolist(), str)
        + _array("double", "sv_node_value", forest.value.tolist(), _double)
        + _array(node_type, "sv_tree_root", forest.roots.tolist(), str)
    )


def _domain_arrays(classifier: StepClassifier) -> str:
    """The domain's bounds as constants (``serving.domain``, every formula there), in the
    Python classifier's checking order, and the series a step needs."""
    domain = classifier.domain
    reaches = domain.reach_index
    needed = sorted({c.series_index for c in classifier.column_features()}
                    | set(domain.bound_rows) | {i for x, y, _ in reaches for i in (x, y)})
    names = ",\n    ".join(json.dumps(n) for n in domain.bound_names())
    return (
        f"const char *const sv_bound_names[SV_N_BOUNDS] = {{\n    {names}\n}};\n\n"
        "/* Physical bounds (the formulas: step_viability.serving.domain): every sample of\n"
        " * series sv_bounded_series[b] within [sv_series_low[b], sv_series_high[b]]. */\n"
        f"#define SV_N_SERIES_BOUNDS {len(domain.bounds)}\n"
        + _array("int", "sv_bounded_series", domain.bound_rows, str)
        + _array("double", "sv_series_low", [b.low for b in domain.bounds], _double)
        + _array("double", "sv_series_high", [b.high for b in domain.bounds], _double)
        + "/* Reach: x*x + y*y <= radius^2 for every sample of (series sv_reach_x[r],\n"
        " * sv_reach_y[r]): the swing foot within the legs' length of the stance foot. */\n"
        f"#define SV_N_REACHES {len(reaches)}\n"
        + _array("int", "sv_reach_x", [x for x, _, _ in reaches], str)
        + _array("int", "sv_reach_y", [y for _, y, _ in reaches], str)
        + _array("double", "sv_reach_squared", [r for _, _, r in reaches], _double)
        + "/* Training envelope of every column: min - margin w .. max + margin w, w = max - min\n"
        f" * floored (serving.domain), margin {domain.envelope.margin!r}. */\n"
        f"#define SV_FIRST_ENVELOPE_BOUND {domain.first_envelope_bound}\n"
        + _array("double", "sv_envelope_low", domain.envelope.low.tolist(), _double)
        + _array("double", "sv_envelope_high", domain.envelope.high.tolist(), _double)
        + "/* The series a step needs (the features' and the bounds'). */\n"
        f"#define SV_N_NEEDED {len(needed)}\n"
        + _array("int", "sv_needed_series", needed, str))


def _source(classifier: StepClassifier, name: str, table_samples: int) -> str:
    columns = classifier.column_features()
    functions: dict[tuple[str, str], str] = {}
    emitted: list[_CFeature] = []
    column_function = []
    for column in columns:
        feature = _validated(column.feature)
        key = (feature.name, repr(sorted(feature.params.items())))
        if key not in functions:
            fn = f"sv_feature_{len(functions)}"
            functions[key] = fn
            part = _EMITTERS[feature.name](fn, feature.params, table_samples)
            part.code = f"/* {_describe(feature)} */\n" + part.code
            emitted.append(part)
        column_function.append(functions[key])

    needed = helpers_with_dependencies(set().union(*(part.helpers for part in emitted)))
    helpers = [code for helper, (_, code) in _HELPERS.items() if helper in needed]

    used_series = sorted({c.series_index for c in columns})
    usable = "".join(
        f"    usable[{s}] = n_samples > 0;\n"
        f"    for (int i = 0; usable[{s}] && i < n_samples; i++) {{\n"
        f"        usable[{s}] = isfinite(series[{s}][i]);\n    }}\n" for s in used_series)
    calls = "".join(
        f"    features[{c}] = usable[{col.series_index}] ? "
        f"{fn}(series[{col.series_index}], n_samples, work) : NAN; /* {col.column} */\n"
        for c, (col, fn) in enumerate(zip(columns, column_function, strict=True)))
    work = "".join(f"    need = {part.work};\n    size = need > size ? need : size;\n"
                   for part in emitted if part.work != "0")
    series_names = ", ".join(json.dumps(s) for s in classifier.series)
    column_names = ",\n    ".join(json.dumps(c) for c in classifier.columns)

    return (_banner(classifier, "/*") + _template(r"""#include "${name}.h"

#include <float.h>
#include <math.h>
#include <stdint.h>
#include <stdlib.h>
#include <string.h>

#ifdef __FAST_MATH__
#error "compile without -ffast-math: the features need IEEE double arithmetic"
#endif

const char *const sv_series_names[SV_N_SERIES] = {${series_names}};
const char *const sv_column_names[SV_N_COLUMNS] = {
    ${column_names}
};
""", name=name, series_names=series_names, column_names=column_names)
        + "".join(helpers) + "\n" + "\n".join(part.code for part in emitted) + "\n"
        + _forest_arrays(classifier.forest) + "\n" + _domain_arrays(classifier)
        + _template(r"""
size_t sv_work_size(int n_samples)
{
    const size_t n = n_samples > 0 ? (size_t)n_samples : 0u;
    size_t size = 1, need;
    (void)n;
    (void)need;
${work}    return size;
}

int sv_features(const double *const series[], int n_samples, double *features, double *work)
{
    int usable[SV_N_SERIES] = {0};
    int undefined = 0;
${usable}${calls}    for (int c = 0; c < SV_N_COLUMNS; c++) {
        undefined += !isfinite(features[c]);
    }
    return undefined;
}

/* float(x) as numpy casts it (IEEE round to nearest); C99 leaves (float)x undefined beyond
 * FLT_MAX: there, values below FLT_MAX + half an ulp (2^103) give FLT_MAX, the rest inf. */
static float sv_to_float(double x)
{
    const double overflow = (double)FLT_MAX + ldexp(1.0, 103);
    if (x >= overflow) return INFINITY;
    if (x <= -overflow) return -INFINITY;
    if (x > FLT_MAX) return FLT_MAX;
    if (x < -FLT_MAX) return -FLT_MAX;
    return (float)x;
}

double sv_forest(const double *features)
{
    float x[SV_N_COLUMNS];
    double total = 0.0;
    for (int c = 0; c < SV_N_COLUMNS; c++) {
        x[c] = sv_to_float(features[c]);
    }
    for (int t = 0; t < SV_N_TREES; t++) {
        int node = sv_tree_root[t];
        while (sv_node_feature[node] >= 0) {
            const double value = (double)x[sv_node_feature[node]];
            node = value <= sv_node_threshold[node] ? sv_node_left[node] : sv_node_right[node];
        }
        total += sv_node_value[node];
    }
    return total / (double)SV_N_TREES;
}

/* An answer without the forest: out of the domain (in_domain 0, p_stable 0) or undefined
 * (in_domain -1, p_stable NaN). Returns 0, not stable. */
static int sv_outside(sv_answer *answer, int in_domain, int bound, double value)
{
    answer->stable = 0;
    answer->in_domain = in_domain;
    answer->bound = bound;
    answer->value = value;
    answer->p_stable = in_domain < 0 ? NAN : 0.0;
    return 0;
}

int sv_answer_work(const double *const series[], int n_samples, double *work,
                   sv_answer *answer)
{
    double features[SV_N_COLUMNS];
    if (n_samples < 1 || n_samples < SV_MIN_SAMPLES) {
        return sv_outside(answer, -1, -1, NAN);
    }
    for (int k = 0; k < SV_N_NEEDED; k++) {
        const double *x = series[sv_needed_series[k]];
        if (x == NULL) {
            return sv_outside(answer, -1, -1, NAN);
        }
        for (int i = 0; i < n_samples; i++) {
            if (!isfinite(x[i])) {
                return sv_outside(answer, -1, -1, NAN);
            }
        }
    }
    for (int b = 0; b < SV_N_SERIES_BOUNDS; b++) {
        const double *x = series[sv_bounded_series[b]];
        double lowest = x[0], highest = x[0];
        for (int i = 1; i < n_samples; i++) {
            lowest = x[i] < lowest ? x[i] : lowest;
            highest = x[i] > highest ? x[i] : highest;
        }
        if (lowest < sv_series_low[b]) {
            return sv_outside(answer, 0, 2 * b, lowest);
        }
        if (highest > sv_series_high[b]) {
            return sv_outside(answer, 0, 2 * b + 1, highest);
        }
    }
    for (int r = 0; r < SV_N_REACHES; r++) {
        const double *x = series[sv_reach_x[r]], *y = series[sv_reach_y[r]];
        double farthest = x[0] * x[0] + y[0] * y[0];
        for (int i = 1; i < n_samples; i++) {
            const double squared = x[i] * x[i] + y[i] * y[i];
            farthest = squared > farthest ? squared : farthest;
        }
        if (farthest > sv_reach_squared[r]) {
            return sv_outside(answer, 0, 2 * SV_N_SERIES_BOUNDS + r, sqrt(farthest));
        }
    }
    if (sv_features(series, n_samples, features, work) > 0) {
        return sv_outside(answer, -1, -1, NAN);
    }
    for (int c = 0; c < SV_N_COLUMNS; c++) {
        if (features[c] < sv_envelope_low[c]) {
            return sv_outside(answer, 0, SV_FIRST_ENVELOPE_BOUND + 2 * c, features[c]);
        }
        if (features[c] > sv_envelope_high[c]) {
            return sv_outside(answer, 0, SV_FIRST_ENVELOPE_BOUND + 2 * c + 1, features[c]);
        }
    }
    answer->p_stable = sv_forest(features);
    answer->stable = answer->p_stable > SV_THRESHOLD;
    answer->in_domain = 1;
    answer->bound = -1;
    answer->value = NAN;
    return answer->stable;
}

int sv_answer_step(const double *const series[], int n_samples, sv_answer *answer)
{
    double *work;
    int stable;
    if (n_samples < 1 || n_samples < SV_MIN_SAMPLES) {
        return sv_outside(answer, -1, -1, NAN);
    }
    work = (double *)malloc(sv_work_size(n_samples) * sizeof(double));
    if (work == NULL) {
        return sv_outside(answer, -1, -1, NAN);
    }
    stable = sv_answer_work(series, n_samples, work, answer);
    free(work);
    return stable;
}

double sv_p_stable_work(const double *const series[], int n_samples, double *work)
{
    sv_answer answer;
    sv_answer_work(series, n_samples, work, &answer);
    return answer.p_stable;
}

double sv_p_stable(const double *const series[], int n_samples)
{
    sv_answer answer;
    sv_answer_step(series, n_samples, &answer);
    return answer.p_stable;
}

int sv_label(double p_stable)
{
    if (isnan(p_stable)) {
        return -1;
    }
    return p_stable > SV_THRESHOLD;
}

int sv_is_stable(const double *const series[], int n_samples)
{
    return sv_label(sv_p_stable(series, n_samples));
}
""", work=work, usable=usable, calls=calls))


def _harness(classifier: StepClassifier, name: str) -> str:
    return _banner(classifier, "/*") + _template(r"""
/* Usage: harness [--features] [--time REPEATS] < steps.txt | harness --columns | --series
 * stdin: n_steps, then per step N and the SV_N_SERIES * N samples (series-major, in
 * sv_series_names order), whitespace separated. stdout, a line per step: "p_stable label
 * in_domain bound value" (%.17g %d %d %d %.17g: label 1 stable / 0 not / -1 undefined, and the
 * sv_answer's in_domain, bound and value), or with --features the SV_N_COLUMNS
 * feature values (%.17g). --time REPEATS also calls sv_p_stable REPEATS times per step and prints
 * "time_us_per_step <mean microseconds>" on stderr. --columns / --series print the column /
 * series names, one a line. */
#define _POSIX_C_SOURCE 199309L

#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#include "${name}.h"

static double now_us(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (double)ts.tv_sec * 1e6 + (double)ts.tv_nsec / 1e3;
}

static int fail(const char *message, long step)
{
    fprintf(stderr, "harness: %s (step %ld)\n", message, step);
    return 2;
}

int main(int argc, char **argv)
{
    int features_mode = 0;
    long repeats = 0, n_steps;
    double elapsed = 0.0;
    volatile double sink = 0.0;
    for (int a = 1; a < argc; a++) {
        if (strcmp(argv[a], "--features") == 0) {
            features_mode = 1;
        } else if (strcmp(argv[a], "--columns") == 0) {
            for (int c = 0; c < SV_N_COLUMNS; c++) {
                printf("%s\n", sv_column_names[c]);
            }
            return 0;
        } else if (strcmp(argv[a], "--series") == 0) {
            for (int k = 0; k < SV_N_SERIES; k++) {
                printf("%s\n", sv_series_names[k]);
            }
            return 0;
        } else if (strcmp(argv[a], "--time") == 0 && a + 1 < argc) {
            repeats = strtol(argv[++a], NULL, 10);
        } else {
            fprintf(stderr, "usage: %s [--features] [--time REPEATS] < steps | --columns | "
                    "--series\n", argv[0]);
            return 2;
        }
    }
    if (scanf("%ld", &n_steps) != 1 || n_steps < 0) {
        return fail("expected the number of steps", -1);
    }
    for (long s = 0; s < n_steps; s++) {
        const double *series[SV_N_SERIES];
        double features[SV_N_COLUMNS];
        double *samples, *work;
        int n;
        if (scanf("%d", &n) != 1 || n < 0) {
            return fail("expected the number of samples", s);
        }
        samples = (double *)malloc(((size_t)n * SV_N_SERIES + 1) * sizeof(double));
        work = (double *)malloc(sv_work_size(n) * sizeof(double));
        if (samples == NULL || work == NULL) {
            return fail("out of memory", s);
        }
        for (size_t i = 0; i < (size_t)n * SV_N_SERIES; i++) {
            if (scanf("%lf", &samples[i]) != 1) {
                return fail("expected a sample", s);
            }
        }
        for (int k = 0; k < SV_N_SERIES; k++) {
            series[k] = samples + (size_t)k * (size_t)n;
        }
        if (features_mode) {
            sv_features(series, n, features, work);
            for (int c = 0; c < SV_N_COLUMNS; c++) {
                printf(c ? " %.17g" : "%.17g", features[c]);
            }
            printf("\n");
        } else {
            sv_answer answer;
            sv_answer_work(series, n, work, &answer);
            printf("%.17g %d %d %d %.17g\n", answer.p_stable, sv_label(answer.p_stable),
                   answer.in_domain, answer.bound, answer.value);
        }
        if (repeats > 0) {
            const double start = now_us();
            for (long r = 0; r < repeats; r++) {
                sink += sv_p_stable(series, n);
            }
            elapsed += now_us() - start;
        }
        free(samples);
        free(work);
    }
    if (repeats > 0 && n_steps > 0) {
        fprintf(stderr, "time_us_per_step %.6g\n", elapsed / ((double)repeats * (double)n_steps));
    }
    (void)sink;
    return 0;
}
""", name=name)


def _makefile(classifier: StepClassifier, name: str) -> str:
    return _banner(classifier, "#") + _template(r"""
# Build: make, or
#   gcc -std=c99 -O2 -ffp-contract=off -o harness harness.c ${name}.c -lm
# Never add -ffast-math: the features rely on IEEE double arithmetic.
CC = gcc
CFLAGS = -O2 -Wall -Wextra

harness: harness.c ${name}.c ${name}.h
	$$(CC) -std=c99 -ffp-contract=off $$(CFLAGS) -o $$@ harness.c ${name}.c -lm

clean:
	rm -f harness

.PHONY: clean
""", name=name)


def c_sources(classifier: StepClassifier, name: str = "step_viability", *,
              table_samples: int = DEFAULT_TABLE_SAMPLES) -> dict[str, str]:
    """C99 sources of ``classifier``: file name → text, for ``<name>.h`` (the API), ``<name>.c``
    (the features the classifier's columns use and the forest), ``harness.c`` and ``Makefile``.

    ``sv_answer_work(series, n, work, &answer)`` answers as :meth:`StepClassifier.answer`
    does: the domain's bounds in the same order with the same constants, then
    ``p_stable = (1/T) Σ_t v_t(leaf_t(x))`` as :meth:`StepClassifier.predict_proba` computes
    it, each leaf found with ``(double)(float)x_f <= threshold``; 0 out of the domain, NaN
    when a feature is undefined or ``n < min_samples``.
    Detrending bases (DFA) and ``log E[R/S]_n`` (corrected Hurst) are baked in for the window
    sizes of series up to ``table_samples`` samples.

    Raises ``ValueError`` for a ``name`` that is not a C identifier, a column whose feature is
    not a registry feature with validated parameters, or a parameter the export cannot honour
    exactly (a ``quantile`` q whose decimal form needs a denominator of 2^63 or more).
    """
    if not _NAME.match(name) or name == HARNESS:
        raise ValueError(f"name {name!r} must be a C identifier other than {HARNESS!r}")
    if not isinstance(table_samples, int) or table_samples < 1:
        raise ValueError(f"table_samples must be a positive integer, got {table_samples!r}")
    if not isinstance(classifier, StepClassifier):
        raise ValueError(f"expected a StepClassifier, got {type(classifier).__name__}")
    return {
        f"{name}.h": _header(classifier, name),
        f"{name}.c": _source(classifier, name, table_samples),
        "harness.c": _harness(classifier, name),
        "Makefile": _makefile(classifier, name),
    }


def write_c_sources(classifier: StepClassifier, directory: Path | str,
                    name: str = "step_viability", *,
                    table_samples: int = DEFAULT_TABLE_SAMPLES) -> list[Path]:
    """Write :func:`c_sources` into ``directory`` (created if needed); returns the paths."""
    directory = Path(directory)
    sources = c_sources(classifier, name, table_samples=table_samples)
    directory.mkdir(parents=True, exist_ok=True)
    paths = []
    for file_name, text in sources.items():
        path = directory / file_name
        path.write_text(text)
        paths.append(path)
    return paths
