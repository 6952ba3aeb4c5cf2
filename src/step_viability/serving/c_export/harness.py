"""The C export's harness: the source of ``harness.c`` and of the ``Makefile`` that builds it,
the compiler flags every build uses, and compiling and running the harness from Python (feed
steps through stdin, read the answers, feature values or the time per step back).

Harness input: whitespace-separated numbers, first the number of steps, then per step its
length ``N`` followed by the ``n_series * N`` samples, series-major in ``classifier.series``
order; :func:`harness_answers` and the others write the samples with ``repr`` (shortest round
trip), so the C side reads exactly the doubles Python holds. Output: one line per step,
``p_stable label in_domain bound value fall`` (``%.17g %d %d %d %.17g %d``), or with
``--features`` the column values; ``--time R`` also prints the mean time of ``sv_p_stable``
per step on stderr; ``--columns`` and ``--series`` print the names (the comment at the top of
the generated ``harness.c`` says the same).

Flags: :data:`COMPILE_FLAGS` always (the generated ``Makefile``'s recipe,
:func:`compile_harness`), :data:`DEFAULT_CFLAGS` unless the caller chooses others (the
``Makefile``'s ``CFLAGS``, ``compile_harness``'s ``flags``).
"""

from __future__ import annotations

import shutil
import subprocess
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from step_viability.serving.c_export.text import banner, template
from step_viability.serving.classifier import Answer, StepClassifier

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

HARNESS = "harness"
"""The harness's source stem and executable name (no export may be called so)."""
COMPILE_FLAGS = ("-std=c99", "-ffp-contract=off")
"""Flags every build needs: ISO C99, and no fused multiply-add (numba does not contract; a
contraction would change the features' rounding)."""
DEFAULT_CFLAGS = ("-O2", "-Wall", "-Wextra")
"""The other flags of a build, unless the caller chooses its own."""


def harness_source(classifier: StepClassifier, name: str) -> str:
    """``harness.c``: a ``main`` around the API of ``<name>.h`` (the formats of the module
    docstring)."""
    return banner(classifier, "/*") + template(r"""
/* Usage: harness [--features] [--time REPEATS] < steps.txt | harness --columns | --series
 * stdin: n_steps, then per step N and the SV_N_SERIES * N samples (series-major, in
 * sv_series_names order), whitespace separated. stdout, a line per step: "p_stable label
 * in_domain bound value fall" (%.17g %d %d %d %.17g %d: label 1 stable / 0 not / -1 undefined,
 * and the sv_answer's in_domain, bound, value and fall), or with --features the SV_N_COLUMNS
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
            printf("%.17g %d %d %d %.17g %d\n", answer.p_stable, sv_label(answer.p_stable),
                   answer.in_domain, answer.bound, answer.value, answer.fall);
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


def makefile(classifier: StepClassifier, name: str) -> str:
    """The ``Makefile`` building the harness: :data:`COMPILE_FLAGS` in the recipe,
    :data:`DEFAULT_CFLAGS` as ``CFLAGS``."""
    standard, *required = COMPILE_FLAGS
    # the comment's one-line build: the standard, -O2, then the rest (as exports always wrote it)
    one_line = " ".join([standard, DEFAULT_CFLAGS[0], *required])
    return banner(classifier, "#") + template(r"""
# Build: make, or
#   gcc ${one_line} -o harness harness.c ${name}.c -lm
# Never add -ffast-math: the features rely on IEEE double arithmetic.
CC = gcc
CFLAGS = ${cflags}

harness: harness.c ${name}.c ${name}.h
	$$(CC) ${compile_flags} $$(CFLAGS) -o $$@ harness.c ${name}.c -lm

clean:
	rm -f harness

.PHONY: clean
""", name=name, one_line=one_line, cflags=" ".join(DEFAULT_CFLAGS),
        compile_flags=" ".join(COMPILE_FLAGS))


def compile_harness(directory: Path | str, cc: str = "gcc", name: str = "step_viability",
                    flags: Sequence[str] = DEFAULT_CFLAGS) -> Path:
    """Compile ``harness.c`` and ``<name>.c`` of ``directory`` with
    ``cc <COMPILE_FLAGS> <flags> ... -lm``; returns the executable.

    Raises ``FileNotFoundError`` when ``cc`` is not on the PATH and ``RuntimeError`` with the
    compiler's output when compilation fails."""
    directory = Path(directory)
    compiler = shutil.which(cc)
    if compiler is None:
        raise FileNotFoundError(f"C compiler {cc!r} not found on the PATH")
    executable = directory / HARNESS
    command = [compiler, *COMPILE_FLAGS, *flags, "-o", str(executable),
               str(directory / "harness.c"), str(directory / f"{name}.c"), "-lm"]
    result = subprocess.run(command, capture_output=True, text=True)
    if result.returncode != 0:
        raise RuntimeError(f"{' '.join(command)} failed:\n{result.stderr}")
    return executable


def _steps_text(steps: Sequence[npt.ArrayLike]) -> str:
    arrays = [np.asarray(step, dtype=np.float64) for step in steps]
    if any(a.ndim != 2 for a in arrays):
        raise ValueError("every step must be a (n_series, N) array")
    if len({a.shape[0] for a in arrays}) > 1:
        raise ValueError(f"steps with different numbers of series: "
                         f"{sorted({a.shape[0] for a in arrays})}")
    lines = [str(len(arrays))]
    for a in arrays:
        lines.append(f"{a.shape[1]} " + " ".join(map(repr, a.ravel().tolist())))
    return "\n".join(lines) + "\n"


def _run(executable: Path | str, steps: Sequence[npt.ArrayLike], *args: str,
         n_series: int) -> subprocess.CompletedProcess[str]:
    text = _steps_text(steps)
    if len(steps) and np.asarray(steps[0]).shape[0] != n_series:
        raise ValueError(f"expected {n_series} series per step, got "
                         f"{np.asarray(steps[0]).shape[0]}")
    result = subprocess.run([str(executable), *args], input=text, capture_output=True,
                            text=True)
    if result.returncode != 0:
        raise RuntimeError(f"{executable} {' '.join(args)} failed ({result.returncode}): "
                           f"{result.stderr.strip()}")
    return result


def harness_columns(executable: Path | str) -> list[str]:
    """The column names compiled into the harness (``harness --columns``)."""
    result = subprocess.run([str(executable), "--columns"], capture_output=True, text=True,
                            check=True)
    return result.stdout.split()


@dataclass(frozen=True)
class HarnessAnswers:
    """The C ``sv_answer`` of every step: ``p_stable`` (0 out of the domain or for a visible
    fall, NaN undefined), ``label`` (1 stable, 0 not, -1 undefined), ``in_domain`` (1, 0, or
    -1 undefined), the first ``bound`` broken (an index of ``StepDomain.bound_names``, -1 if
    none), the ``value`` that broke it or fell (NaN if none) and the visible ``fall`` (an
    index of ``serving.falls.FALL_BOUNDS``, -1 if none)."""

    p_stable: FloatArray
    label: IntArray
    in_domain: IntArray
    bound: IntArray
    value: FloatArray
    fall: IntArray


def harness_answers(executable: Path | str, steps: Sequence[npt.ArrayLike]) -> HarnessAnswers:
    """The C harness's answer for every step, each a ``(n_series, N)`` array in
    ``classifier.series`` order."""
    n_series = _harness_series(executable)
    result = _run(executable, steps, n_series=n_series)
    rows = [line.split() for line in result.stdout.splitlines()]
    if len(rows) != len(steps) or any(len(row) != 6 for row in rows):
        raise RuntimeError(f"expected {len(steps)} lines of 6 fields from the harness, got "
                           f"{result.stdout[:200]!r}")
    columns = list(zip(*rows, strict=True)) or [()] * 6
    p_stable, label, in_domain, bound, value, fall = (np.array(c, dtype=str) for c in columns)
    return HarnessAnswers(p_stable.astype(np.float64), label.astype(np.int64),
                          in_domain.astype(np.int64), bound.astype(np.int64),
                          value.astype(np.float64), fall.astype(np.int64))


def agreement(c: HarnessAnswers, expected: Sequence[Answer]) -> dict[str, Any]:
    """How the C answers ``c`` compare with Python's ``expected`` (``StepClassifier.answer``)
    on the same steps: ``labels_equal``, ``domain_equal`` (in-domain flags and first broken
    bounds), ``falls_equal`` (the visible falls' bounds), ``max_abs_diff`` of ``p_stable``,
    ``n_out_of_domain`` and ``n_visible_falls``."""
    return {
        "labels_equal": bool(np.array_equal(c.label, [a.stable for a in expected])),
        "domain_equal": bool(np.array_equal(c.in_domain, [a.in_domain for a in expected])
                             and np.array_equal(c.bound, [a.first_bound for a in expected])),
        "falls_equal": bool(np.array_equal(c.fall, [a.fall_bound for a in expected])),
        "max_abs_diff": float(np.max(np.abs(c.p_stable - [a.p_stable for a in expected]),
                                     initial=0.0)),
        "n_out_of_domain": sum(not a.in_domain for a in expected),
        "n_visible_falls": sum(a.fall is not None for a in expected),
    }


def run_harness(executable: Path | str, steps: Sequence[npt.ArrayLike]
                ) -> tuple[FloatArray, IntArray]:
    """``p_stable`` and the label of every step (:func:`harness_answers`)."""
    answers = harness_answers(executable, steps)
    return answers.p_stable, answers.label


def harness_features(executable: Path | str, steps: Sequence[npt.ArrayLike]) -> FloatArray:
    """The forest inputs of every step as the C harness computes them: ``(n_steps, n_columns)``,
    NaN where a feature is undefined."""
    n_series = _harness_series(executable)
    result = _run(executable, steps, "--features", n_series=n_series)
    values = [[float(v) for v in line.split()] for line in result.stdout.splitlines()]
    if len(values) != len(steps):
        raise RuntimeError(f"expected {len(steps)} lines from the harness, got {len(values)}")
    return np.array(values, dtype=np.float64).reshape(len(steps), -1)


def time_harness(executable: Path | str, steps: Sequence[npt.ArrayLike],
                 repeats: int = 100) -> float:
    """Mean wall time of one ``sv_p_stable`` call [µs] over ``steps``, each called ``repeats``
    times (``harness --time``)."""
    n_series = _harness_series(executable)
    result = _run(executable, steps, "--time", str(int(repeats)), n_series=n_series)
    for line in result.stderr.splitlines():
        if line.startswith("time_us_per_step"):
            return float(line.split()[1])
    raise RuntimeError(f"no timing in the harness output: {result.stderr.strip()}")


def _harness_series(executable: Path | str) -> int:
    """SV_N_SERIES of the harness (``harness --series``)."""
    result = subprocess.run([str(executable), "--series"], capture_output=True, text=True,
                            check=True)
    return len(result.stdout.split())
