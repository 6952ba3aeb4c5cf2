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

States whose trunk starts outside ``trunk_range`` are never stable in practice (none of the
paper run's 2,818): their search converges to a plan that needs the fall slack, and a
certified plan, of a state inside the range, is not the nearest such plan. With
``psv.outside_start_library`` the library also holds the *min-slack plans* of such states
(the unstable outcome's plan on the default mesh, labelled with the cold search), and a
state outside the range starts from the nearest of those instead, with the same distance
(scaled over the min-slack states): on 75 outside states 10% fewer IPOPT iterations and the
same 75 outcomes (docs/psv.md). The two sets are :class:`WarmStarts`.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from step_viability.psv.params import TRUNK_ANGLE, PSVParams, outside_trunk_range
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


@dataclass(frozen=True)
class WarmStarts:
    """The first starts a library gives the search: its ``certified`` plans and, with
    ``psv.outside_start_library``, its ``min_slack`` plans of states outside ``trunk_range``
    (either may be None, not both)."""

    certified: PlanLibrary | None = None
    min_slack: PlanLibrary | None = None

    def __post_init__(self) -> None:
        if self.certified is None and self.min_slack is None:
            raise ValueError("warm starts need certified or min-slack plans")

    def min_slack_for(self, s1: np.ndarray, trunk_range: tuple[float, float]) -> bool:
        """S1 starts from a min-slack plan: its trunk is outside ``trunk_range`` and there
        are min-slack plans."""
        return (self.min_slack is not None
                and bool(outside_trunk_range(float(s1[TRUNK_ANGLE]), trunk_range)))

    def start_for(self, s1: np.ndarray, trunk_range: tuple[float, float]) -> np.ndarray | None:
        """The first start of S1: the nearest min-slack plan when S1's trunk is outside
        ``trunk_range`` and there are min-slack plans, else the nearest certified plan, else
        None (the cold first start)."""
        plans = self.min_slack if self.min_slack_for(s1, trunk_range) else self.certified
        return None if plans is None else plans.start_for(s1)


def distance_scale(states: np.ndarray) -> np.ndarray:
    """σ_i: the standard deviation of each coordinate over ``states`` (1 where it is 0)."""
    sigma = np.asarray(states, dtype=float).std(axis=0)
    return np.where(sigma > 0, sigma, 1.0)


def library_of(states: np.ndarray, plans: Sequence[np.ndarray | None],
               kind: str = "certified plan",
               parameter: str = "psv.warm_start_library") -> PlanLibrary:
    """The library of the states whose plan is not None (``plans`` in the order of
    ``states``), scaled over those states; an error naming ``parameter`` when there is no
    ``kind`` of plan."""
    kept = [i for i, plan in enumerate(plans) if plan is not None]
    if not kept:
        raise ValueError(f"the warm-start library holds no {kind} ({len(plans)} states "
                         f"drawn): draw more with {parameter}, or set it to null")
    chosen = np.asarray(states, dtype=float)[kept]
    matrix = np.array([plans[i] for i in kept], dtype=float).reshape(len(kept), -1)
    return PlanLibrary(states=chosen, plans=matrix, scale=distance_scale(chosen))


def warm_starts_of(settings: PSVParams, states: np.ndarray, statuses: Sequence[str],
                   plans: Sequence[np.ndarray | None]) -> WarmStarts | None:
    """The warm starts of the search of ``settings`` from the library rows (``states``, their
    cold-search ``statuses`` and plans, None where a row has none): the plans of the stable
    rows are the certified ones (with ``psv.warm_start_library``), those of the unstable
    rows the min-slack ones (with ``psv.outside_start_library``); None when neither is set.
    An error when a set that is asked for holds no plan."""
    def plans_of(status: str) -> list[np.ndarray | None]:
        return [plan if row == status else None for row, plan in zip(statuses, plans,
                                                                     strict=True)]

    if settings.warm_start_library is None and settings.outside_start_library is None:
        return None
    certified = (None if settings.warm_start_library is None
                 else library_of(states, plans_of("stable")))
    min_slack = (None if settings.outside_start_library is None
                 else library_of(states, plans_of("unstable"), "min-slack plan",
                                 "psv.outside_start_library"))
    return WarmStarts(certified=certified, min_slack=min_slack)


def library_digest(starts: WarmStarts) -> str:
    """SHA-256 of the warm starts' content (the states and plans of each set, float64, C
    order, and which set is absent): what the label fingerprint names, whatever file format
    holds them."""
    digest = hashlib.sha256()
    for name, library in (("certified", starts.certified), ("min_slack", starts.min_slack)):
        digest.update(name.encode())
        for array in () if library is None else (library.states, library.plans):
            digest.update(repr(array.shape).encode())
            digest.update(np.ascontiguousarray(array, dtype=np.float64).tobytes())
    return digest.hexdigest()
