"""Building and running the C export's harness (``serving.embedded`` writes the sources):
compile with a C compiler, feed steps through stdin, read the answers (probabilities, labels,
the domain decision), feature values or the time per step back.

The harness's input and output formats are those of ``serving.embedded`` (its module
docstring, and the comment at the top of the generated ``harness.c``).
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

from step_viability.serving.classifier import Answer
from step_viability.serving.embedded import HARNESS

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]
# Always: C99, and no fused multiply-add (it would change the features' rounding).
COMPILE_FLAGS = ("-std=c99", "-ffp-contract=off")


def compile_harness(directory: Path | str, cc: str = "gcc", name: str = "step_viability",
                    flags: Sequence[str] = ("-O2", "-Wall", "-Wextra")) -> Path:
    """Compile ``harness.c`` and ``<name>.c`` of ``directory`` with
    ``cc -std=c99 -ffp-contract=off <flags> ... -lm``; returns the executable.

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
    """The C ``sv_answer`` of every step: ``p_stable`` (0 out of the domain, NaN undefined),
    ``label`` (1 stable, 0 not, -1 undefined), ``in_domain`` (1, 0, or -1 undefined), the
    first ``bound`` broken (an index of ``StepDomain.bound_names``, -1 if none) and the
    ``value`` that broke it (NaN if none)."""

    p_stable: FloatArray
    label: IntArray
    in_domain: IntArray
    bound: IntArray
    value: FloatArray


def harness_answers(executable: Path | str, steps: Sequence[npt.ArrayLike]) -> HarnessAnswers:
    """The C harness's answer for every step, each a ``(n_series, N)`` array in
    ``classifier.series`` order."""
    n_series = _harness_series(executable)
    result = _run(executable, steps, n_series=n_series)
    rows = [line.split() for line in result.stdout.splitlines()]
    if len(rows) != len(steps) or any(len(row) != 5 for row in rows):
        raise RuntimeError(f"expected {len(steps)} lines of 5 fields from the harness, got "
                           f"{result.stdout[:200]!r}")
    columns = list(zip(*rows, strict=True)) or [()] * 5
    p_stable, label, in_domain, bound, value = (np.array(c, dtype=str) for c in columns)
    return HarnessAnswers(p_stable.astype(np.float64), label.astype(np.int64),
                          in_domain.astype(np.int64), bound.astype(np.int64),
                          value.astype(np.float64))


def agreement(c: HarnessAnswers, expected: Sequence[Answer]) -> dict[str, Any]:
    """How the C answers ``c`` compare with Python's ``expected`` (``StepClassifier.answer``)
    on the same steps: ``labels_equal``, ``domain_equal`` (in-domain flags and first broken
    bounds), ``max_abs_diff`` of ``p_stable`` and ``n_out_of_domain``."""
    return {
        "labels_equal": bool(np.array_equal(c.label, [a.stable for a in expected])),
        "domain_equal": bool(np.array_equal(c.in_domain, [a.in_domain for a in expected])
                             and np.array_equal(c.bound, [a.first_bound for a in expected])),
        "max_abs_diff": float(np.max(np.abs(c.p_stable - [a.p_stable for a in expected]),
                                     initial=0.0)),
        "n_out_of_domain": sum(not a.in_domain for a in expected),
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
