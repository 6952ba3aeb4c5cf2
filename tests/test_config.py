"""params.yaml validation: the repository's file loads, and bad values stop every dataset
stage before any work, with a message naming the parameter."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
import yaml

from conftest import REPO_ROOT, merge, stage_environment
from step_viability.config import ParamsError, load_params, parse_params


def repo_params() -> dict[str, Any]:
    return yaml.safe_load((REPO_ROOT / "params.yaml").read_text())


def test_the_repository_params_load_with_quick_as_default() -> None:
    params = load_params(REPO_ROOT / "params.yaml")
    assert params.profile == "quick"
    assert set(params.profiles) >= {"quick", "paper"}
    assert params.profiles["paper"].n_label == 2600  # sized: test_dataset_sampling
    assert params.profiles["paper"].n_per_class == 4000
    assert params.layout(Path("w")).metrics("initial") == Path("w/reports/metrics/initial.json")
    paper = parse_params(merge(repo_params(), {"profile": "paper", "reports": "reports/paper"}))
    assert paper.layout(Path("w")).metrics("initial") == Path(
        "w/reports/paper/metrics/initial.json")
    assert paper.layout(Path("w")).label_audit == Path("w/reports/benchmarks/label_audit.json")
    assert paper.layout(Path("w")).labels == Path("w/data/labels.parquet")
    assert params.dataset.grid.angle_step == pytest.approx(0.3140)
    assert params.dataset.filters.max_capture_steps == 3
    assert params.modeling.cv.n_splits >= 2  # the modeling sections, defaults when absent


def test_the_tiny_profile_writes_to_its_own_ignored_directory() -> None:
    """A smoke run leaves the committed reports/ alone: tiny has its own results directory,
    git ignores everything there but the (empty) baseline/ the report stage reads, and it
    tunes with more trials than TPE's random start-up."""
    params = load_params(REPO_ROOT / "params.yaml")
    tiny = params.profiles["tiny"]
    assert tiny.reports == Path("reports/tiny")
    assert len({p.reports for p in params.profiles.values()}) == len(params.profiles)
    assert tiny.tuning_trials > params.tuning.n_startup_trials
    tiny_params = parse_params(merge(repo_params(), {"profile": "tiny",
                                                     "reports": "reports/tiny"}))
    assert tiny_params.modeling.tuning.n_trials == tiny.tuning_trials
    assert params.modeling.tuning.n_trials == params.tuning.n_trials  # quick: null
    ignored = subprocess.run(
        ["git", "check-ignore", "--no-index", "reports/tiny/metrics/initial.json",
         "reports/tiny/report.md", "reports/report.md", "reports/tiny/baseline"],
        cwd=REPO_ROOT, capture_output=True, text=True).stdout.split()
    assert ignored == ["reports/tiny/metrics/initial.json", "reports/tiny/report.md"]
    assert (REPO_ROOT / "reports" / "tiny" / "baseline").is_dir()


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"profile": "fast"}, "profile: 'fast' is not one of tiny, quick, paper"),
        ({"profiles": {"quick": {"n_per_class": -5}}}, "profiles.quick.n_per_class: must be >= 1"),
        ({"profiles": {"quick": {"n_label": -1}}}, "profiles.quick.n_label: must be >= 1"),
        ({"dataset": {"filters": {"max_capture_steps": 0}}},
         "dataset.filters.max_capture_steps: must be >= 1"),
        ({"dataset": {"grid": {"max_speed": 1.0}}}, "dataset.grid: .*max_speed"),
        ({"dataset": {"label_sampling": {"variable": "S1_Q9"}}},
         "dataset.label_sampling.variable"),
        ({"dataset": {"label_sampling": {"method": "border"}}},
         "dataset.label_sampling: .*stop_at_n_per_class needs method: uniform"),
        ({"psv": {"warm_start_max_iter": 500}}, "psv: .*warm_start_max_iter must be at most"),
        ({"psv": {"outside_start_library": 80}}, "psv.outside_start_library: unknown parameter"),
        ({"psv": {"stored_step": "other"}}, "psv.stored_step"),
        ({"psv": {"planner_capture_weight": 1.0}},
         "psv: .*planner_capture_weight weighs the label-blind planner"),
        ({"dataset": {"filters": {"capture_step_time": 0}}},
         "dataset.filters.capture_step_time: must be > 0"),
        ({"compute": {"retries": -1}}, "compute.retries: must be >= 0"),
        ({"dataset": {"balance": {"unstable_causes": []}}},
         "dataset.balance: .*unstable_causes must name at least one cause"),
        ({"dataset": {"balance": {"unstable_causes": ["step3"]}}},
         "dataset.balance.unstable_causes"),
        ({"dataset": {"seeds": 3}}, "dataset.seeds: unknown parameter"),
        ({"psv": {"tol": 0}}, "psv.tol: must be > 0"),
        ({"dataset": {"grid": {"max_speed": 24.0}}},
         "dataset.grid.max_speed .* must not exceed psv.max_angular_velocity"),
        ({"profiles": {"tiny": {"n_per_class": 3}}},
         "profiles.tiny.n_per_class must be at least cv.n_splits"),
        ({"profile": "paper"}, "reports: 'reports' is not the results directory of profile "
         "'paper' .*-S reports=reports/paper"),
        ({"reports": "reports/paper"}, "reports: 'reports/paper' is not the results directory "
         "of profile 'quick'"),
    ],
)
def test_bad_values_name_the_parameter(overrides: dict[str, Any], message: str) -> None:
    with pytest.raises(ParamsError, match=message):
        parse_params(merge(repo_params(), overrides))


def test_a_default_profile_missing_from_profiles_is_rejected() -> None:
    params = repo_params()
    del params["profile"]
    del params["profiles"]["quick"]
    with pytest.raises(ParamsError, match="profile: 'quick' is not one of"):
        parse_params(params)


@pytest.mark.parametrize(
    ("stage", "overrides", "message"),
    [
        ("label", {"profile": "fast"}, "profile: 'fast' is not one of"),
        ("profile", {"profile": "paper"}, "run with -S profile=paper -S reports=reports/paper"),
        ("balance", {"profiles": {"quick": {"n_per_class": -5}}},
         "profiles.quick.n_per_class: must be >= 1"),
        ("conditions", {"dataset": {"filters": {"max_capture_steps": 0}}},
         "dataset.filters.max_capture_steps: must be >= 1"),
    ],
)
def test_stages_stop_before_any_work(stage: str, overrides: dict[str, Any], message: str,
                                     tmp_path: Path) -> None:
    params = tmp_path / "params.yaml"
    params.write_text(yaml.safe_dump(merge(repo_params(), overrides)))
    (tmp_path / "dvc.yaml").write_text("stages: {}\n")
    started = time.monotonic()
    result = subprocess.run(
        [sys.executable, str(REPO_ROOT / "stages" / f"{stage}.py"), "--params", str(params)],
        cwd=tmp_path, env=stage_environment(), capture_output=True, text=True, timeout=120)
    assert result.returncode == 2, result.stderr
    assert message in result.stderr
    # Nothing was computed or written: no data, no reports, no MLflow store.
    assert sorted(path.name for path in tmp_path.iterdir()) == ["dvc.yaml", "params.yaml"]
    assert time.monotonic() - started < 60


def test_the_balance_causes_are_the_psv_causes():
    from typing import get_args

    from step_viability.dataset.params import UnstableCause
    from step_viability.psv.outcome import CAUSES

    assert get_args(UnstableCause) == CAUSES


def test_a_profile_sizes_its_own_library():
    from step_viability.dataset.params import ProfileParams, library_size

    assert library_size(200, ProfileParams(n_per_class=5)) == 200
    assert library_size(200, ProfileParams(n_per_class=5, n_library=20)) == 20
    assert library_size(None, ProfileParams(n_per_class=5, n_library=20)) is None
    params = load_params("params.yaml")
    assert params.profiles["tiny"].n_library < params.psv.warm_start_library
