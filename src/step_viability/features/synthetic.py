"""Synthetic gait-like steps, for the tests and the benchmark of the features (the real step table
comes from the dataset stage).

Over a step's phase ``t ∈ [0, 1]``: trunk angle ``Q3`` a drift plus an oscillation [rad], CoM
height ``CoM_y`` an arc around the hip height [m], swing-foot ``PSW_x`` a smooth step forward and
``PSW_y`` a lift-and-land arc [m], each with small white noise. Every step draws its own amplitudes.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import numpy.typing as npt

SERIES = ("Q3", "CoM_y", "PSW_x", "PSW_y")


def synthetic_step(n_samples: int, rng: np.random.Generator) -> dict[str, npt.NDArray[np.float64]]:
    """One step of ``n_samples`` samples of each of ``SERIES``."""
    t = np.linspace(0.0, 1.0, n_samples)
    step_length = rng.uniform(0.05, 0.3)
    sway = rng.uniform(0.01, 0.05) * np.sin(
        2 * np.pi * rng.uniform(0.5, 2.0) * t + rng.uniform(0, 6)
    )
    series = {
        "Q3": rng.normal(-0.1, 0.05) + rng.normal(0.0, 0.1) * t + sway,
        "CoM_y": rng.uniform(0.5, 0.56) - rng.uniform(0.0, 0.04) * (t - 0.5) ** 2,
        "PSW_x": step_length * (3 * t**2 - 2 * t**3 - 0.5),
        "PSW_y": rng.uniform(0.01, 0.05) * np.sin(np.pi * t) ** rng.uniform(1.0, 3.0),
    }
    return {name: x + rng.normal(0.0, 1e-3, n_samples) for name, x in series.items()}


def synthetic_steps(lengths: Sequence[int], seed: int) -> dict[str, list[npt.NDArray[np.float64]]]:
    """Steps of the given lengths, as one list of arrays per series."""
    rng = np.random.default_rng(seed)
    steps = [synthetic_step(n, rng) for n in lengths]
    return {name: [step[name] for step in steps] for name in SERIES}
