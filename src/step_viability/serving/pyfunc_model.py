"""The MLflow pyfunc of the champion, logged as models-from-code (this file is the model).

Input: one row per planned step, one column per series of the champion (e.g. ``Q3``,
``CoM_y``, ``PSW_x``, ``PSW_y``), each cell the series' samples at 1 kHz. Output: one row
per step (:func:`output_frame`), ``p_stable`` (the forest's probability of a stable step; 0
outside the domain and for a visible fall), ``stable`` (in the domain, no visible fall and
``p_stable > threshold``, the operating point chosen by the register stage), ``in_domain`` and
``domain`` (the bounds of ``serving.domain`` the step broke; empty in the domain) and
``visible_fall`` (the PSV bound its series cross, ``serving.falls``, e.g. ``"Q3 above
psv.trunk_range"``; empty when they do not).

Every request is validated (``serving.classifier.validated_steps``) before any feature is
computed; a bad one raises ``MlflowException`` with ``INVALID_PARAMETER_VALUE`` and a message
naming the problem (at most ``messages.MAX_MESSAGE_CHARS`` characters: it may quote the
request), which the scoring server answers with HTTP 400 (it would answer 500 to any other
exception, and lets NaN and extra columns through to the model by itself).

The one param, ``threshold`` (declared in the signature, ``registry.signature``), replaces the
registered operating point for one request; it must be a finite number in [0, 1] (400
otherwise); absent or null, the registered threshold applies.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from mlflow.exceptions import MlflowException
from mlflow.models import set_model
from mlflow.protos.databricks_pb2 import INVALID_PARAMETER_VALUE
from mlflow.pyfunc import PythonModel, PythonModelContext

from step_viability.serving.artifact import CHAMPION_ARTIFACT, load_classifier
from step_viability.serving.classifier import Answer, StepClassifier, StepInputError
from step_viability.serving.messages import shorten


def _is_batch_column(value: Any) -> bool:
    return (isinstance(value, np.ndarray) and value.ndim == 2) or (
        isinstance(value, list) and bool(value) and isinstance(value[0], list | np.ndarray))


def _rows(model_input: Any) -> list[Mapping[str, Any]]:
    """The steps of a request as ``{series: samples}`` mappings: a table (one row per step),
    a list of such mappings, one mapping, or a mapping of columns of steps (``inputs``)."""
    if isinstance(model_input, pd.DataFrame):
        names = list(model_input.columns)
        if len(set(names)) < len(names):
            repeated = sorted({n for n in names if names.count(n) > 1}, key=str)
            raise StepInputError(f"series given more than once: {repeated}")
        # plain zip over the cells: DataFrame.to_dict costs more than the features
        return [dict(zip(names, row, strict=True))
                for row in model_input.to_numpy(dtype=object)]
    if isinstance(model_input, Mapping):
        if model_input and all(_is_batch_column(v) for v in model_input.values()):
            counts = {k: len(v) for k, v in model_input.items()}
            if len(set(counts.values())) > 1:
                raise StepInputError(f"columns hold different numbers of steps: {counts}")
            return [{k: v[i] for k, v in model_input.items()}
                    for i in range(next(iter(counts.values())))]
        return [model_input]
    if isinstance(model_input, list) and all(isinstance(r, Mapping) for r in model_input):
        return model_input
    raise StepInputError(f"expected a table of steps (one column per series), got "
                         f"{type(model_input).__name__}")


def _threshold(params: Mapping[str, Any] | None, registered: float) -> float:
    """The request's ``threshold`` param (``registry.signature``), or the registered
    operating point when it is absent or null; a finite number in [0, 1]."""
    value = (params or {}).get("threshold")
    if value is None:
        return registered
    if not isinstance(value, int | float) or isinstance(value, bool) or not (
            math.isfinite(value) and 0.0 <= value <= 1.0):
        raise StepInputError(f"params: threshold must be a finite number in [0, 1], got "
                             f"{value!r}")
    return float(value)


OUTPUT_COLUMNS = pd.Index(["p_stable", "stable", "in_domain", "domain", "visible_fall"],
                          dtype=object)


def output_frame(answers: Sequence[Answer]) -> pd.DataFrame:
    """The answers as the output table: ``p_stable`` (float), ``stable``, ``in_domain``
    (bool), ``domain`` (str, empty in the domain) and ``visible_fall`` (str, empty when the
    step does not visibly fall)."""
    p_stable = np.array([a.p_stable for a in answers])
    stable = np.array([a.stable for a in answers], dtype=bool)
    in_domain = np.array([a.in_domain for a in answers], dtype=bool)
    domain = np.array([a.domain for a in answers], dtype=object)
    falls = np.array([a.visible_fall for a in answers], dtype=object)
    # For one step DataFrame({...}) costs 0.1 ms, as much as the features (pandas infers a
    # string dtype for the names and the reasons); _from_arrays takes the columns as they are,
    # for a fifth of that. A private method: pandas is pinned in the model's requirements
    # (registry.SERVED_PACKAGES), and tests/test_serving.py checks the table it makes.
    return pd.DataFrame._from_arrays(
        [p_stable, stable, in_domain, domain, falls],
        columns=OUTPUT_COLUMNS, index=pd.RangeIndex(len(answers)), verify_integrity=False)


class StepViabilityModel(PythonModel):
    """Raw series → features → compiled forest (module docstring)."""

    classifier: StepClassifier

    def load_context(self, context: PythonModelContext) -> None:
        self.classifier = load_classifier(Path(context.artifacts[CHAMPION_ARTIFACT]))
        # Compile the numba kernels now, not on the first request (forest and features
        # directly: the warm-up step need not be in the domain).
        n = max(self.classifier.min_samples, 64)
        warm_up = self.classifier.validated([{s: np.sin(np.linspace(0.0, 3.0 + i, n)) for i, s
                                              in enumerate(self.classifier.series)}])
        self.classifier.predict_proba(warm_up)
        self.classifier.answer(warm_up)

    # No type hints: MLflow would read them as an input schema and warn; the signature
    # logged with the model is the schema.
    def predict(self, context, model_input, params=None):  # noqa: ANN001, ANN201
        classifier = self.classifier
        try:
            threshold = _threshold(params, classifier.threshold)
            steps = classifier.validated(_rows(model_input))
            answers = classifier.answer(steps, threshold)
        except StepInputError as error:
            raise MlflowException(shorten(str(error)),
                                  error_code=INVALID_PARAMETER_VALUE) from None
        return output_frame(answers)


set_model(StepViabilityModel())
