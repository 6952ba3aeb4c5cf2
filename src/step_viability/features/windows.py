"""The parameter types of the scaling features (``advanced.corr_dim``, ``advanced.hurst_rs``,
``advanced.dfa``): log-spaced window sizes and radii, their defaults, and the sizes and radii
they give. A light module (numpy and pydantic, no numba): the ``features:`` section of
params.yaml validates with it (``features.params``).
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import Annotated, Self

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field, model_validator

IntArray = npt.NDArray[np.int64]
FloatArray = npt.NDArray[np.float64]


def read_only(array: npt.NDArray) -> npt.NDArray:
    """``array``, frozen: the caches hand out the same array to every caller."""
    array.setflags(write=False)
    return array


class LogSpacedWindows(BaseModel):
    """Window sizes for R/S and DFA, spaced evenly on a log scale and relative to N.

    ``n_0 = min``, then the distinct ``⌊min · factor^i⌋`` for ``i = 0, 1, ...`` while
    ``min · factor^i <= max_fraction · N``: nolds ``logarithmic_n(min, max_fraction·N, factor)``.
    """

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)

    min: Annotated[int, Field(ge=2)]
    max_fraction: Annotated[float, Field(gt=0.0, lt=1.0)]
    factor: Annotated[float, Field(gt=1.0)]

    def sizes(self, n_samples: int) -> IntArray:
        """The window sizes for a series of ``n_samples``; empty when ``max_fraction·N <= min``."""
        return _window_sizes(self, n_samples)


@lru_cache(maxsize=4096)
def _window_sizes(windows: LogSpacedWindows, n_samples: int) -> IntArray:
    largest = windows.max_fraction * n_samples
    if largest <= windows.min:
        return read_only(np.empty(0, dtype=np.int64))
    steps = math.floor(math.log(largest / windows.min) / math.log(windows.factor))
    sizes = [windows.min]
    for i in range(steps + 1):
        size = math.floor(windows.min * windows.factor**i)
        if size > sizes[-1]:
            sizes.append(size)
    return read_only(np.array(sizes, dtype=np.int64))


class LogSpacedRadii(BaseModel):
    """Radii for the correlation sum, in units of the series' sample standard deviation s (ddof 1).

    ``r_k = (min · s) · factor^k`` for ``k = 0 .. ⌊log(max/min) / log(factor)⌋``: nolds
    ``logarithmic_r(min·s, max·s, factor)``, whose default is ``(0.1, 0.5, 1.03)``.
    """

    model_config = ConfigDict(extra="forbid", frozen=True, strict=True)

    min: Annotated[float, Field(gt=0.0)]
    max: Annotated[float, Field(gt=0.0)]
    factor: Annotated[float, Field(gt=1.0)]

    @model_validator(mode="after")
    def _at_least_two_radii(self) -> Self:
        if self.max < self.min * self.factor:
            raise ValueError("max must be at least min * factor, so that two radii can be fitted")
        return self

    def powers(self) -> FloatArray:
        """``factor^k`` for every radius ``k``."""
        return _radius_powers(self)


@lru_cache(maxsize=256)
def _radius_powers(radii: LogSpacedRadii) -> FloatArray:
    count = math.floor(math.log(radii.max / radii.min) / math.log(radii.factor)) + 1
    return read_only(np.array([radii.factor**k for k in range(count)]))


CORR_DIM_RADII = LogSpacedRadii(min=0.1, max=0.5, factor=1.03)  # nolds' default
HURST_WINDOWS = LogSpacedWindows(min=8, max_fraction=0.25, factor=1.2)
DFA_WINDOWS = LogSpacedWindows(min=4, max_fraction=0.1, factor=1.2)  # nolds' default
