"""The export's own files: ``<name>.h`` (the API), ``<name>.c`` (the features the
classifier's columns use, the runtime helpers they need, the forest and the domain as
``static const`` arrays, the API's functions), and :func:`c_sources`, which adds the
harness and its Makefile (``c_export.harness``)."""

from __future__ import annotations

import json
import re
from pathlib import Path

from step_viability.serving.c_export.emitters import CFeature, feature_code, validated
from step_viability.serving.c_export.harness import HARNESS, harness_source, makefile
from step_viability.serving.c_export.helpers import INCLUDES, helper_code
from step_viability.serving.c_export.text import banner, c_array, c_double, int_type, template
from step_viability.serving.classifier import StepClassifier
from step_viability.serving.falls import BOUND_ABOVE, BOUND_SERIES, FALL_BOUNDS
from step_viability.serving.forest import FlatForest

DEFAULT_TABLE_SAMPLES = 1024

_NAME = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


def _header(classifier: StepClassifier, name: str) -> str:
    guard = f"{name.upper()}_H"
    return banner(classifier, "/*") + template(r"""#ifndef ${guard}
#define ${guard}

#include <stddef.h>

#define SV_N_SERIES ${n_series}
#define SV_N_COLUMNS ${n_columns}
#define SV_MIN_SAMPLES ${min_samples}
#define SV_THRESHOLD ${threshold}
#define SV_N_BOUNDS ${n_bounds}
#define SV_N_FALL_BOUNDS ${n_fall_bounds}

/* Series names in input order, and the forest's input columns. */
extern const char *const sv_series_names[SV_N_SERIES];
extern const char *const sv_column_names[SV_N_COLUMNS];

/* The domain (step_viability.serving.domain; constants in the .c file): bound b is
 * sv_bound_names[b], checked in that order: the physical bounds on every sample of a series
 * (lower then upper end), the swing foot's reach, then the training envelope of every column
 * (lower then upper end). */
extern const char *const sv_bound_names[SV_N_BOUNDS];

/* The visible-fall rule (step_viability.serving.falls; constants in the .c file), checked
 * after the physical bounds and before the features: bound k is sv_fall_names[k]. */
extern const char *const sv_fall_names[SV_N_FALL_BOUNDS];

/* The answer for one step (step_viability.serving.classifier.Answer). */
typedef struct {
    int stable;      /* 1: in the domain, no visible fall and p_stable > SV_THRESHOLD; 0
                      * otherwise */
    int in_domain;   /* 1 in the domain (also for a visible fall); 0 out of it (bound, value);
                      * -1 undefined: fewer than SV_MIN_SAMPLES samples, a series it needs NULL
                      * or with a non-finite sample, or an undefined feature (a request Python
                      * refuses) */
    int bound;       /* the first bound broken, an index into sv_bound_names; -1 if none */
    double value;    /* what broke it or fell: a series' min or max sample, the swing foot's
                      * largest distance from the stance foot, a feature; NaN if none */
    double p_stable; /* the forest's P(stable) in the domain, 0 out of it or for a visible
                      * fall, NaN if undefined */
    int fall;        /* the visible fall, an index into sv_fall_names; -1 if none */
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

/* The answer's p_stable: the forest's in the domain, 0 out of it or for a visible fall, NaN if
 * undefined. */
double sv_p_stable_work(const double *const series[], int n_samples, double *work);

/* sv_p_stable_work with a workspace from malloc (NaN if the allocation fails). */
double sv_p_stable(const double *const series[], int n_samples);

/* 1 if p_stable > SV_THRESHOLD, 0 if not (also out of the domain or for a visible fall), -1 if
 * p_stable is NaN. */
int sv_label(double p_stable);

/* sv_label(sv_p_stable(series, n_samples)). */
int sv_is_stable(const double *const series[], int n_samples);

#endif
""", guard=guard, n_series=len(classifier.series), n_columns=len(classifier.columns),
        min_samples=int(classifier.min_samples), threshold=c_double(classifier.threshold),
        n_bounds=len(classifier.domain.bound_names()), n_fall_bounds=len(FALL_BOUNDS))


def _forest_arrays(forest: FlatForest) -> str:
    leaf_feature = int(forest.feature.min(initial=-1))
    feature_type = int_type(leaf_feature, int(forest.feature.max(initial=0)))
    node_type = int_type(-1, max(forest.n_nodes, 1))
    return (
        f"#define SV_N_TREES {forest.n_trees}\n"
        + c_array(feature_type, "sv_node_feature", forest.feature.tolist(), str)
        + c_array("double", "sv_node_threshold", forest.threshold.tolist(), c_double)
        + c_array(node_type, "sv_node_left", forest.left.tolist(), str)
        + c_array(node_type, "sv_node_right", forest.right.tolist(), str)
        + c_array("double", "sv_node_value", forest.value.tolist(), c_double)
        + c_array(node_type, "sv_tree_root", forest.roots.tolist(), str)
    )


def _fall_arrays(classifier: StepClassifier) -> tuple[str, list[int]]:
    """The visible-fall rule's constants (``serving.falls``, every formula there) per bound of
    ``FALL_BOUNDS``, and the rows it reads: ``sv_fall_series[k]`` -1 when the bound is not
    checked (no rule, or its series is not the classifier's)."""
    rule, rows = classifier.falls, dict(classifier.fall_rows)
    checked = [rows.get(s, -1) for s in BOUND_SERIES]
    none = (0.0,) * len(FALL_BOUNDS)
    limits, tolerances = (none, none) if rule is None else (rule.limits, rule.tolerances)
    names = ",\n    ".join(json.dumps(n) for n in FALL_BOUNDS)
    return (
        f"const char *const sv_fall_names[SV_N_FALL_BOUNDS] = {{\n    {names}\n}};\n\n"
        "/* Visible falls (the formulas: step_viability.serving.falls): series\n"
        " * sv_fall_series[k] (-1: not checked) falls by bound k when its excess, the limit minus\n"
        " * its lowest sample (its highest minus the limit where sv_fall_above[k]), is above\n"
        f" * sv_fall_tolerance[k]. {'No rule: nothing is checked.' if rule is None else ''} */\n"
        + c_array("int", "sv_fall_series", checked, str)
        + c_array("int", "sv_fall_above", [int(above) for above in BOUND_ABOVE], str)
        + c_array("double", "sv_fall_limit", limits, c_double)
        + c_array("double", "sv_fall_tolerance", tolerances, c_double)), [
            r for r in checked if r >= 0]


def _domain_arrays(classifier: StepClassifier) -> str:
    """The domain's bounds and the fall rule as constants (``serving.domain``,
    ``serving.falls``, every formula there), in the Python classifier's checking order, and
    the series a step needs."""
    domain = classifier.domain
    reaches = domain.reach_index
    falls, fall_rows = _fall_arrays(classifier)
    needed = sorted({c.series_index for c in classifier.column_features()}
                    | set(domain.bound_rows) | {i for x, y, _ in reaches for i in (x, y)}
                    | set(fall_rows))
    names = ",\n    ".join(json.dumps(n) for n in domain.bound_names())
    return (
        f"const char *const sv_bound_names[SV_N_BOUNDS] = {{\n    {names}\n}};\n\n"
        "/* Physical bounds (the formulas: step_viability.serving.domain): every sample of\n"
        " * series sv_bounded_series[b] within [sv_series_low[b], sv_series_high[b]]. */\n"
        f"#define SV_N_SERIES_BOUNDS {len(domain.bounds)}\n"
        + c_array("int", "sv_bounded_series", domain.bound_rows, str)
        + c_array("double", "sv_series_low", [b.low for b in domain.bounds], c_double)
        + c_array("double", "sv_series_high", [b.high for b in domain.bounds], c_double)
        + "/* Reach: x*x + y*y <= radius^2 for every sample of (series sv_reach_x[r],\n"
        " * sv_reach_y[r]): the swing foot within the legs' length of the stance foot. */\n"
        f"#define SV_N_REACHES {len(reaches)}\n"
        + c_array("int", "sv_reach_x", [x for x, _, _ in reaches], str)
        + c_array("int", "sv_reach_y", [y for _, y, _ in reaches], str)
        + c_array("double", "sv_reach_squared", [r for _, _, r in reaches], c_double)
        + "/* Training envelope of every column: min - margin w .. max + margin w, w = max - min\n"
        f" * floored (serving.domain), margin {domain.envelope.margin!r}. */\n"
        f"#define SV_FIRST_ENVELOPE_BOUND {domain.first_envelope_bound}\n"
        + c_array("double", "sv_envelope_low", domain.envelope.low.tolist(), c_double)
        + c_array("double", "sv_envelope_high", domain.envelope.high.tolist(), c_double)
        + falls
        + "/* The series a step needs (the features', the bounds' and the fall rule's). */\n"
        f"#define SV_N_NEEDED {len(needed)}\n"
        + c_array("int", "sv_needed_series", needed, str))


def _source(classifier: StepClassifier, name: str, table_samples: int) -> str:
    columns = classifier.column_features()
    functions: dict[tuple[str, str], str] = {}
    emitted: list[CFeature] = []
    column_function = []
    for column in columns:
        feature = validated(column.feature)
        key = (feature.name, repr(sorted(feature.params.items())))
        if key not in functions:
            fn = f"sv_feature_{len(functions)}"
            functions[key] = fn
            emitted.append(feature_code(fn, feature, table_samples))
        column_function.append(functions[key])

    helpers = helper_code(set().union(*(part.helpers for part in emitted)))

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
    includes = "".join(f"#include <{header}>\n" for header in INCLUDES)

    return (banner(classifier, "/*") + template(r"""#include "${name}.h"

${includes}
#ifdef __FAST_MATH__
#error "compile without -ffast-math: the features need IEEE double arithmetic"
#endif

const char *const sv_series_names[SV_N_SERIES] = {${series_names}};
const char *const sv_column_names[SV_N_COLUMNS] = {
    ${column_names}
};
""", name=name, includes=includes, series_names=series_names, column_names=column_names)
        + "".join(helpers) + "\n" + "\n".join(part.code for part in emitted) + "\n"
        + _forest_arrays(classifier.forest) + "\n" + _domain_arrays(classifier)
        + template(r"""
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
    answer->fall = -1;
    return 0;
}

/* The answer for a visible fall by bound k, value the sample beyond it: in the domain, not
 * stable, p_stable 0, the forest not asked. Returns 0. */
static int sv_falls(sv_answer *answer, int k, double value)
{
    sv_outside(answer, 1, -1, value);
    answer->fall = k;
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
    for (int k = 0; k < SV_N_FALL_BOUNDS; k++) {
        const double *x;
        double extreme;
        if (sv_fall_series[k] < 0) {
            continue;
        }
        x = series[sv_fall_series[k]];
        extreme = x[0];
        for (int i = 1; i < n_samples; i++) {
            extreme = sv_fall_above[k] ? (x[i] > extreme ? x[i] : extreme)
                                       : (x[i] < extreme ? x[i] : extreme);
        }
        if ((sv_fall_above[k] ? extreme - sv_fall_limit[k] : sv_fall_limit[k] - extreme)
                > sv_fall_tolerance[k]) {
            return sv_falls(answer, k, extreme);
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
    answer->fall = -1;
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


def c_sources(classifier: StepClassifier, name: str = "step_viability", *,
              table_samples: int = DEFAULT_TABLE_SAMPLES) -> dict[str, str]:
    """C99 sources of ``classifier``: file name → text, for ``<name>.h`` (the API), ``<name>.c``
    (the features the classifier's columns use and the forest), ``harness.c`` and ``Makefile``.

    ``sv_answer_work(series, n, work, &answer)`` answers as :meth:`StepClassifier.answer`
    does: the domain's physical bounds, the visible-fall rule and the envelope in the same
    order with the same constants, then
    ``p_stable = (1/T) Σ_t v_t(leaf_t(x))`` as :meth:`StepClassifier.predict_proba` computes
    it, each leaf found with ``(double)(float)x_f <= threshold``; 0 out of the domain and for
    a visible fall, NaN when a feature is undefined or ``n < min_samples``.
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
        "harness.c": harness_source(classifier, name),
        "Makefile": makefile(classifier, name),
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
