"""A fixed library of certified plans whose nearest one is the first start of the PSV search.

The default first start (``initial_guesses``) is a crude motion: a Hermite path from S1 to
its mirror image with zero torques, from which IPOPT needs about 140 iterations to reach a
certificate. A certified plan of another state, even several grid steps away, is a better
start (``docs/psv.md``: 20% less time per label and 14% fewer iterations side by side, the
same labels). The library holds the certificates of a fixed set of states, labelled with the
cold search; the search of any state S1 then replaces its first start by the plan of the
library state nearest to S1 in the scaled L1 distance

    d(S1, S_j) = Σ_i |S1_i − S_j,i| / σ_i,   σ_i = the standard deviation of coordinate i
                                              over the library's states (1 where it is 0),

over the library states other than S1 itself (a state does not start from its own plan,
from which IPOPT does not always return to it), the lowest index winning a tie. The library
depends on nothing but its states and the PSV settings, so a label is as deterministic as
before; re-deriving it needs the library file (``data/psv_library.parquet``, a DVC output),
whose content :func:`library_digest` names.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from step_viability.psv.params import PSVParams
from step_viability.robot.model import N_Q


@dataclass(frozen=True)
class PlanLibrary:
    """Certified plans (``plans``, one decision vector of the default mesh per row) of the
    states ``states`` (S1, one per row), and the scale σ of the distance (see the module)."""

    states: np.ndarray
    plans: np.ndarray
    scale: np.ndarray

    def __post_init__(self) -> None:
        if self.states.ndim != 2 or self.states.shape[1] != 2 * N_Q:
            raise ValueError(f"library states must be (k, {2 * N_Q}), got {self.states.shape}")
        if self.plans.ndim != 2 or len(self.plans) != len(self.states):
            raise ValueError("a library needs one plan per state")
        if len(self.states) == 0:
            raise ValueError("a plan library needs at least one certified plan")

    def nearest(self, s1: np.ndarray) -> int:
        """Index of the library state nearest to S1 other than S1 itself (scaled L1; the
        lowest index on a tie; S1's own index only if the library holds nothing else)."""
        distance = (np.abs(self.states - np.asarray(s1, dtype=float)) / self.scale).sum(axis=1)
        others = np.where(distance > 0, distance, np.inf)
        return int(np.argmin(others)) if np.isfinite(others).any() else 0

    def start_for(self, s1: np.ndarray) -> np.ndarray:
        """The plan of the nearest library state: the first start of S1's search."""
        return self.plans[self.nearest(s1)]


def distance_scale(states: np.ndarray) -> np.ndarray:
    """σ_i: the standard deviation of each coordinate over ``states`` (1 where it is 0)."""
    sigma = np.asarray(states, dtype=float).std(axis=0)
    return np.where(sigma > 0, sigma, 1.0)


def library_of(states: np.ndarray, plans: Sequence[np.ndarray | None]) -> PlanLibrary:
    """The library of the states whose plan is not None (``plans`` in the order of
    ``states``), scaled over those states; an error naming ``psv.warm_start_library`` when
    there is no plan."""
    kept = [i for i, plan in enumerate(plans) if plan is not None]
    if not kept:
        raise ValueError("the warm-start library holds no certified plan "
                         f"({len(plans)} states drawn): draw more with "
                         "psv.warm_start_library, or set it to null")
    chosen = np.asarray(states, dtype=float)[kept]
    matrix = np.array([plans[i] for i in kept], dtype=float).reshape(len(kept), -1)
    return PlanLibrary(states=chosen, plans=matrix, scale=distance_scale(chosen))


def warm_starts_of(settings: PSVParams, states: np.ndarray, statuses: Sequence[str],
                   plans: Sequence[np.ndarray | None]) -> PlanLibrary | None:
    """The library of the search of ``settings`` from the library rows (``states``, their
    cold-search ``statuses`` and plans, None where a row has none): the plans of the stable
    rows; None without ``psv.warm_start_library``. An error when it holds no plan."""
    if settings.warm_start_library is None:
        return None
    return library_of(states, [plan if row == "stable" else None
                               for row, plan in zip(statuses, plans, strict=True)])


def library_digest(library: PlanLibrary) -> str:
    """SHA-256 of the library's content (its states and plans, float64, C order): what the
    label fingerprint names, whatever file format holds them."""
    digest = hashlib.sha256()
    for array in (library.states, library.plans):
        digest.update(repr(array.shape).encode())
        digest.update(np.ascontiguousarray(array, dtype=np.float64).tobytes())
    return digest.hexdigest()
