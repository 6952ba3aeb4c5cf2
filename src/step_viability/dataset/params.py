"""The ``dataset`` section of params.yaml and the profiles: the grid and filters of section
2.3 (:class:`~step_viability.dataset.grid.GridParams`, :class:`FilterParams`), where in the
pool to label, the coverage cells and the seed of every random choice of the conditions,
label and balance stages; and :class:`ProfileParams`, the scale of a run (docs/dataset.md)."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, model_validator

from step_viability.dataset.grid import GridParams
from step_viability.dataset.schema import POOL_SCHEMA
from step_viability.section import ParamsSection
from step_viability.workspace import DEFAULT_REPORTS


class FilterParams(ParamsSection):
    """Thresholds of the filters that are not step limits: the ``dataset.filters`` section of
    params.yaml (the CoM height floor and ℓ_max come from ``psv``).

    ``capture_step_time`` is Δt_min of the point-mass capturability filter, the idealised
    model's shortest step; null takes the full robot's shortest step,
    ``psv.step_duration[0]``. They may differ: the filter is an optimistic pre-filter, and a
    point mass can step faster than the five-link robot, so a shorter Δt_min keeps states
    the full robot might still save (docs/calibration.md)."""

    min_com_vertical_velocity: float = Field(-0.6, description="[m/s]")
    max_capture_steps: int = Field(3, ge=1, description="N of the N-step capturability filter")
    capture_step_time: float | None = Field(
        None, gt=0.0, description="[s] Δt_min of the capturability filter (null: "
        "psv.step_duration[0])")


POOL_QUANTITIES = tuple(name for name in POOL_SCHEMA.names if name != "condition_id")
# the causes of an unstable label (psv.outcome.CAUSES; a test keeps the two equal)
UnstableCause = Literal["step1", "step2", "capture_point"]


class BalanceParams(ParamsSection):
    """``dataset.balance``: which unstable labels the balanced table holds against the stable
    ones, by cause (``psv/search.py``). The default leaves out ``step1``, the states whose
    stored step 1 itself needs the fall slack: its series cross a bound, so the failure is
    visible in them, and the served model answers such a step by rule
    (``serving/falls.py``). They stay in ``labels.parquet`` and are counted. A sequential
    label run (``label_sampling.stop_at_n_per_class``) counts the unstable rows of these
    causes only."""

    unstable_causes: tuple[UnstableCause, ...] = ("step2", "capture_point")

    @model_validator(mode="after")
    def _distinct_causes(self) -> BalanceParams:
        if not self.unstable_causes or len(set(self.unstable_causes)) < len(
                self.unstable_causes):
            raise ValueError("unstable_causes must name at least one cause, each once, got "
                             f"{list(self.unstable_causes)}")
        return self


class LabelSamplingParams(ParamsSection):
    """``dataset.label_sampling``: where in the pool a labelled subset (``n_label`` set) is
    drawn; with ``n_label: null`` the whole pool is labelled and this section is unused.

    ``method: uniform`` (the default) draws the subset uniformly, so its stable fraction
    estimates the pool's. ``method: border`` is a stratified round-robin
    (``step_viability.dataset.sampling``): equal shares over ``bins`` equal-width bins of
    the label-free pool column ``variable`` over ``value_range`` (rows outside it are never
    drawn), and inside each bin equal shares over the coverage cells of the ten
    initial-state variables, e.g. two bins of the initial CoM vertical velocity over
    [−0.6, −0.2] m/s, next to the −0.6 m/s filter (docs/dataset.md). ``variable``,
    ``value_range`` and ``bins`` are also the bins of the label report in both methods.

    ``stop_at_n_per_class: true`` (uniform only) labels the draw in its order and stops at
    the shortest prefix holding the profile's ``n_per_class`` stable and unstable rows, so
    ``n_label`` is then the most it labels; the stable fraction's interval is then that of
    inverse sampling (``stats.inverse_sampling_interval``). ``n_label: null`` labels the
    whole pool whatever this says.
    """

    method: Literal["uniform", "border"] = "uniform"
    variable: Literal[POOL_QUANTITIES] = "S1_dCoM_y"  # type: ignore[valid-type]
    value_range: tuple[float, float] = (-0.6, -0.2)
    bins: int = Field(2, ge=1)
    stop_at_n_per_class: bool = False

    @model_validator(mode="after")
    def _ordered_range(self) -> LabelSamplingParams:
        lo, hi = self.value_range
        if not lo < hi:
            raise ValueError(f"value_range must satisfy low < high, got {self.value_range}")
        if self.stop_at_n_per_class and self.method != "uniform":
            raise ValueError("stop_at_n_per_class needs method: uniform (a border draw's "
                             "prefixes are not a uniform sample)")
        return self


class DatasetParams(ParamsSection):
    """``dataset``: the grid and filters of section 2.3, the sampling, the causes the balanced
    table holds, and the seed of every random choice of the conditions, label and balance
    stages."""

    grid: GridParams = GridParams()
    filters: FilterParams = FilterParams()
    label_sampling: LabelSamplingParams = LabelSamplingParams()
    balance: BalanceParams = BalanceParams()
    coverage_bins: int = Field(
        2, ge=1, le=8,
        description="equal-width bins per state variable; cells are their combinations")
    seed: int = Field(0, ge=0)


class ProfileParams(ParamsSection):
    """One scale of the pipeline: how many pool conditions to label (``null``: the whole
    pool), how many stable and unstable steps the balanced table keeps per class, how many
    labelled continuous states the held-out set holds (``dataset.holdout``; 0: none), the
    unstable causes it balances when they differ from ``dataset.balance``'s, how many states
    its warm-start library draws when not ``psv.warm_start_library`` (a smoke run needs few;
    the library's content digest is in the label fingerprint), and the directory of its
    committed results (the top-level ``reports`` must name it)."""

    n_label: int | None = Field(None, ge=1)
    n_per_class: int = Field(ge=1)
    n_holdout: int = Field(0, ge=0, description="labelled held-out states (docs/holdout.md)")
    unstable_causes: tuple[UnstableCause, ...] | None = Field(
        None, description="this profile's dataset.balance.unstable_causes (null: that one)")
    n_library: int | None = Field(
        None, ge=1, description="states drawn for this profile's warm-start library (null: "
        "psv.warm_start_library)")
    reports: Path = DEFAULT_REPORTS


def balanced_causes(balance: BalanceParams, profile: ProfileParams) -> tuple[str, ...]:
    """The causes of the unstable labels the balanced table holds: the profile's
    ``unstable_causes`` when it sets them (a smoke run may take every cause), else
    ``dataset.balance``'s."""
    if profile.unstable_causes is not None:
        return BalanceParams(unstable_causes=profile.unstable_causes).unstable_causes
    return balance.unstable_causes


def library_size(warm_start_library: int | None, profile: ProfileParams) -> int | None:
    """How many pool states the warm-start library draws: none without a library
    (``psv.warm_start_library: null``), else the profile's ``n_library`` when it sets one,
    else ``psv.warm_start_library``."""
    if warm_start_library is None:
        return None
    return profile.n_library if profile.n_library is not None else warm_start_library


def sequential_stop(sampling: LabelSamplingParams, profile: ProfileParams) -> int | None:
    """The per-class count at which labelling stops (``stop_at_n_per_class``: the profile's
    ``n_per_class``), or ``None`` for a fixed-size run (no stop, or the whole pool)."""
    if sampling.stop_at_n_per_class and profile.n_label is not None:
        return profile.n_per_class
    return None
