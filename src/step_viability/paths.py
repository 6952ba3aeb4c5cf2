"""Where every stage's inputs and outputs live: :class:`PathTable`, the one path table
(``dvc.yaml`` declares the same paths), and the profile a run uses when params.yaml names
none (``DEFAULT_PROFILE``) with its results directory (``DEFAULT_REPORTS``). Standard
library only."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

DEFAULT_PROFILE = "quick"
DEFAULT_REPORTS = Path("reports")


@dataclass(frozen=True)
class PathTable:
    """Every input and output path of the stages, under ``root`` (the workspace: the
    directory of ``dvc.yaml``). ``reports`` is the profile's results directory relative to
    ``root`` (params ``reports``: ``reports`` for the quick profile, ``reports/paper`` for the
    paper's), so two profiles' committed results live side by side; ``data/`` and
    ``models/`` are DVC's cache-backed workspace, shared by the profiles."""

    root: Path = Path(".")
    reports: Path = DEFAULT_REPORTS

    @property
    def reports_dir(self) -> Path:
        return self.root / self.reports

    @property
    def profile_record(self) -> Path:
        """The profile stage's record of the active profile (checked before any stage)."""
        return self.root / "data" / "profile.json"

    @property
    def conditions(self) -> Path:
        """The pool of the conditions stage."""
        return self.root / "data" / "conditions.parquet"

    @property
    def library_shards(self) -> Path:
        """The library stage's result shards (a persistent DVC output: resumable)."""
        return self.root / "data" / "psv_library" / "shards"

    @property
    def plan_library(self) -> Path:
        """The warm-start library of certified plans (psv/library.py)."""
        return self.root / "data" / "psv_library.parquet"

    @property
    def label_shards(self) -> Path:
        """The label stage's result shards (a persistent DVC output: resumable)."""
        return self.root / "data" / "labels" / "shards"

    @property
    def label_timing(self) -> Path:
        """The label stage's wall times (not deterministic, not cached)."""
        return self.root / "data" / "labels" / "timing.parquet"

    @property
    def labels(self) -> Path:
        return self.root / "data" / "labels.parquet"

    @property
    def steps(self) -> Path:
        return self.root / "data" / "steps.parquet"

    @property
    def holdout(self) -> Path:
        """The held-out set of continuous states (docs/holdout.md), keyed by holdout_id."""
        return self.root / "data" / "holdout.parquet"

    @property
    def holdout_dir(self) -> Path:
        """The holdout stage's shards (persistent), wall times and sampler record."""
        return self.root / "data" / "holdout"

    def holdout_result(self, name: str) -> Path:
        """``scores`` or ``metrics`` of the holdout_score stage, or ``cv_groups``: the
        grouped against random CV."""
        return self.reports_dir / "holdout" / f"{name}.json"

    def features(self, family: str) -> Path:
        return self.root / "data" / "features" / f"{family}.parquet"

    def feature_issues(self, family: str) -> Path:
        """The steps where a feature of ``family`` could not be computed."""
        return self.root / "data" / "features" / f"{family}.issues.json"

    @property
    def dataset_dir(self) -> Path:
        return self.reports_dir / "dataset"

    def dataset_report(self, name: str) -> Path:
        """``conditions``, ``labels``, ``solver_time`` or ``balance``: a dataset stage's
        summary."""
        return self.dataset_dir / f"{name}.json"

    @property
    def solver_time_figure(self) -> Path:
        return self.dataset_dir / "solver_time.png"

    def oof(self, name: str) -> Path:
        return self.reports_dir / "oof" / f"{name}.csv"

    def metrics(self, name: str) -> Path:
        return self.reports_dir / "metrics" / f"{name}.json"

    def roc(self, name: str) -> Path:
        return self.reports_dir / "plots" / f"roc_{name}.csv"

    def model(self, name: str) -> Path:
        return self.root / "models" / f"{name}.skops"

    @property
    def importance_dir(self) -> Path:
        return self.reports_dir / "importance"

    def importance(self, family: str) -> Path:
        """The importance stage of ``family``: ranking, per-series and top-k tables."""
        return self.importance_dir / family / "importance.json"

    def shap(self, family: str) -> Path:
        return self.importance_dir / family / "shap.csv"

    @property
    def ablation_dir(self) -> Path:
        return self.reports_dir / "ablation"

    def ablation_metrics(self, family: str) -> Path:
        """The DVC metrics of ablate@<family>: per arm the 8 metrics, with ``k``."""
        return self.ablation_dir / family / "metrics.json"

    def ablation_details(self, family: str) -> Path:
        return self.ablation_dir / family / "details.json"

    def ablation_oof(self, family: str) -> Path:
        return self.ablation_dir / family / "oof.csv"

    def ablation_roc(self, family: str) -> Path:
        return self.ablation_dir / family / "roc.csv"

    @property
    def tuning_dir(self) -> Path:
        return self.reports_dir / "tuning"

    def tuning(self, family: str) -> Path:
        return self.tuning_dir / f"{family}.json"

    @property
    def baseline_dir(self) -> Path:
        """A committed snapshot of an earlier run's results (labels.json, findings.json,
        metrics/<name>.json, about.json) that the report compares this run with."""
        return self.reports_dir / "baseline"

    @property
    def label_audit(self) -> Path:
        """The label audit (``benchmarks/label_audit.py --json``), committed with the labels."""
        return self.root / DEFAULT_REPORTS / "benchmarks" / "label_audit.json"

    @property
    def report(self) -> Path:
        return self.reports_dir / "report.md"

    @property
    def figures_dir(self) -> Path:
        return self.reports_dir / "figures"

    @property
    def findings(self) -> Path:
        return self.reports_dir / "findings.json"

    @property
    def champion_dir(self) -> Path:
        return self.root / "models" / "champion"

    @property
    def embedded_dir(self) -> Path:
        return self.root / "models" / "embedded"

    @property
    def serving_dir(self) -> Path:
        return self.reports_dir / "serving"

    @property
    def champion_record(self) -> Path:
        return self.serving_dir / "champion.json"

    def run_record(self, stage: str) -> Path:
        """The run-id record of ``stage`` (``tracking``): declare it in the stage's ``outs``."""
        return self.reports_dir / "runs" / f"{stage}.json"
