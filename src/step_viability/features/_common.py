"""Array conventions shared by every feature function.

A *batch* is a C-contiguous float64 array of shape ``(n_series, N)``: one series per row, all of
the same length ``N >= 1``, finite values. A feature maps a batch to one float64 value per row.
Extraction (``extract.py``) guarantees these conditions before calling a feature.
"""

from __future__ import annotations

import numba
import numpy as np
import numpy.typing as npt

Batch = npt.NDArray[np.float64]
Values = npt.NDArray[np.float64]


@numba.njit(cache=True, fastmath=False)  # explicit: never inherit a caller's fastmath
def row_deviations(row: npt.NDArray[np.float64], out: npt.NDArray[np.float64]) -> None:
    """``out = x - μ`` for one series, computed as ``(x_i - x_1) - mean(x - x_1)``.

    Shifting by the first sample makes the deviations of a constant series exactly zero
    (``np.mean`` of 3 x 0.1 is 0.10000000000000002, not 0.1) and keeps the moments accurate for a
    series with a large offset. When the shifted values and their sum are exact (small integers,
    say), a sample equal to the mean gets a deviation of exactly 0.
    """
    first = row[0]
    total = 0.0
    for value in row:
        total += value - first
    mean = total / row.size
    for i in range(row.size):
        out[i] = (row[i] - first) - mean


@numba.njit(cache=True, fastmath=False)  # explicit: never inherit a caller's fastmath
def fit_slope(xs: npt.NDArray[np.float64], ys: npt.NDArray[np.float64], count: int) -> float:
    """Least-squares slope of ``ys[:count]`` on ``xs[:count]``; NaN for fewer than two points."""
    if count < 2:
        return np.nan
    mean_x = 0.0
    mean_y = 0.0
    for i in range(count):
        mean_x += xs[i]
        mean_y += ys[i]
    mean_x /= count
    mean_y /= count
    sxx = 0.0
    sxy = 0.0
    for i in range(count):
        sxx += (xs[i] - mean_x) * (xs[i] - mean_x)
        sxy += (xs[i] - mean_x) * (ys[i] - mean_y)
    if sxx == 0.0:
        return np.nan
    return sxy / sxx
