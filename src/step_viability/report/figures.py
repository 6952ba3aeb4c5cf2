"""The report's figures (the paper's Figures 3–6, a SHAP summary, the tuning trials), drawn
on plain matplotlib ``Figure`` objects (Agg, no pyplot state) from the tidy tables the
stages write; :func:`save_png` writes them byte-reproducibly.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from step_viability.workspace import write_figure  # noqa: E402

DPI = 120
COLORS = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown",
          "tab:pink", "tab:gray", "tab:olive", "tab:cyan")
METHOD_LABELS = {"mdi": "MDI", "extra_trees": "Extra Trees", "permutation": "Permutation",
                 "shap": "SHAP", "pca": "PCA", "full": "all features"}


def in_method_order(names: list[str]) -> list[str]:
    """``names`` with the known methods first, in ``METHOD_LABELS`` order."""
    order = list(METHOD_LABELS)
    return sorted(names, key=lambda n: (order.index(n) if n in order else len(order), n))


def label_of(name: str) -> str:
    """Display name of a method or arm (``extra_trees`` → ``Extra Trees``)."""
    return METHOD_LABELS.get(name, name)


def save_png(figure: Figure, path: Path) -> None:
    """Write ``figure`` as PNG at a fixed dpi without the software/date metadata, so equal
    figures give equal bytes (atomically)."""
    write_figure(figure, path, dpi=DPI, bbox_inches="tight", metadata={"Software": None})


def roc_area(roc: pd.DataFrame) -> float:
    """Trapezoidal area under ROC points (columns ``fpr``, ``tpr``)."""
    return float(np.trapezoid(roc["tpr"].to_numpy(), roc["fpr"].to_numpy()))


def _grid(n_panels: int, width: float, height: float, max_columns: int = 3):
    columns = min(n_panels, max_columns)
    rows = -(-n_panels // columns)
    figure = Figure(figsize=(width * columns, height * rows))
    axes = figure.subplots(rows, columns, squeeze=False).ravel()
    for unused in axes[n_panels:]:
        unused.set_visible(False)
    return figure, axes[:n_panels]


def roc_figure(panels: Mapping[str, Mapping[str, pd.DataFrame]], title: str) -> Figure:
    """One ROC panel per key of ``panels`` (panel title → curve label → ROC points), each
    curve labelled with its area; the chance diagonal dashed."""
    figure, axes = _grid(len(panels), 4.2, 4.0)
    for ax, (panel, curves) in zip(axes, panels.items(), strict=True):
        for color, (name, roc) in zip(COLORS, curves.items(), strict=False):
            ax.plot(roc["fpr"], roc["tpr"], color=color, lw=1.5,
                    label=f"{label_of(name)} (AUC {roc_area(roc):.3f})")
        ax.plot([0, 1], [0, 1], ls="--", color="0.6", lw=0.8)
        ax.set_xlim(0, 1)
        ax.set_ylim(0, 1.01)
        ax.set_aspect("equal")
        ax.set_xlabel("false positive rate (1 − specificity)")
        ax.set_ylabel("true positive rate (recall)")
        ax.set_title(panel)
        ax.legend(loc="lower right", fontsize=7)
    figure.suptitle(title)
    figure.tight_layout()
    return figure


def series_importance_figure(by_series: pd.DataFrame) -> Figure:
    """Paper Figure 4: per family, the percentage of importance each series gets from each
    method, as grouped bars (columns ``family``, ``method``, ``series``, ``percent``)."""
    families = list(dict.fromkeys(by_series["family"]))
    figure, axes = _grid(len(families), 4.6, 3.4)
    for ax, family in zip(axes, families, strict=True):
        rows = by_series[by_series["family"] == family]
        table = rows.pivot_table(index="series", columns="method", values="percent",
                                 aggfunc="sum", sort=False).fillna(0.0)
        table = table.loc[table.mean(axis=1).sort_values(ascending=False, kind="stable").index,
                          in_method_order(list(table.columns))]
        width = 0.8 / max(table.shape[1], 1)
        positions = np.arange(len(table))
        for i, (color, method) in enumerate(zip(COLORS, table.columns, strict=False)):
            ax.bar(positions + (i - (table.shape[1] - 1) / 2) * width, table[method], width,
                   color=color, label=label_of(method))
        ax.set_xticks(positions, table.index, rotation=45, ha="right")
        ax.set_ylabel("importance [%]")
        ax.set_title(family)
        ax.legend(fontsize=7)
    figure.suptitle("Aggregated feature importance per series (paper Figure 4)")
    figure.tight_layout()
    return figure


def top_features_figure(top: pd.DataFrame) -> Figure:
    """Paper Figure 5: one panel per (family, method), its top features as horizontal bars,
    best on top (columns ``family``, ``method``, ``feature``, ``percent``, ``rank``)."""
    families = list(dict.fromkeys(top["family"]))
    methods = in_method_order(list(dict.fromkeys(top["method"])))
    figure = Figure(figsize=(3.6 * len(methods), 2.9 * len(families)))
    axes = figure.subplots(len(families), len(methods), squeeze=False)
    for row, family in enumerate(families):
        for column, method in enumerate(methods):
            ax = axes[row, column]
            rows = top[(top["family"] == family) & (top["method"] == method)].sort_values("rank")
            ax.barh(np.arange(len(rows)), rows["percent"], color=COLORS[column % len(COLORS)])
            ax.set_yticks(np.arange(len(rows)), rows["feature"], fontsize=6)
            ax.invert_yaxis()
            ax.tick_params(axis="x", labelsize=7)
            ax.set_title(f"{family} · {label_of(method)}", fontsize=8)
            if row == len(families) - 1:
                ax.set_xlabel("importance [%]", fontsize=7)
    figure.suptitle("Top-ranked features per family and method (paper Figure 5)")
    figure.tight_layout()
    return figure


def shap_summary_figure(shap_long: pd.DataFrame, max_display: int = 10) -> Figure:
    """A SHAP summary ("beeswarm") per family: the ``max_display`` features of largest mean
    |SHAP| (top first), one dot per explained step at its SHAP value for the stable class,
    coloured by the feature's value rank within the step sample (blue low, red high). Columns
    ``family``, ``row_id``, ``feature``, ``shap``, ``value``. Vertical jitter is seeded."""
    families = list(dict.fromkeys(shap_long["family"]))
    figure, axes = _grid(len(families), 4.8, 0.35 * max_display + 1.4)
    rng = np.random.default_rng(0)
    scatter = None
    for ax, family in zip(axes, families, strict=True):
        rows = shap_long[shap_long["family"] == family]
        order = (rows.assign(magnitude=rows["shap"].abs()).groupby("feature", sort=False)
                 ["magnitude"].mean().sort_values(ascending=False, kind="stable"))
        features = list(order.index[:max_display])
        for y, feature in enumerate(features):
            values = rows[rows["feature"] == feature]
            colour = values["value"].rank(pct=True).to_numpy()
            jitter = rng.uniform(-0.3, 0.3, len(values))
            scatter = ax.scatter(values["shap"], y + jitter, c=colour, cmap="coolwarm",
                                 vmin=0, vmax=1, s=6, linewidths=0)
        ax.axvline(0.0, color="0.5", lw=0.8)
        ax.set_yticks(np.arange(len(features)), features, fontsize=7)
        ax.invert_yaxis()
        ax.set_xlabel("SHAP value (impact on P(stable))")
        ax.set_title(family)
    figure.subplots_adjust(wspace=0.55)
    if scatter is not None:
        bar = figure.colorbar(scatter, ax=list(axes), fraction=0.02)
        bar.set_label("feature value (rank: low → high)")
    figure.suptitle("SHAP summary of the held-out predictions")
    return figure


def tuning_figure(trials: pd.DataFrame, scoring: str) -> Figure:
    """Per family, every trial's mean inner score (one colour per outer fold, the all-rows
    study in black) and each study's best-so-far line (columns ``family``, ``study``,
    ``trial``, ``value``)."""
    families = list(dict.fromkeys(trials["family"]))
    figure, axes = _grid(len(families), 4.2, 3.2)
    for ax, family in zip(axes, families, strict=True):
        rows = trials[trials["family"] == family]
        for i, (study, study_rows) in enumerate(rows.groupby("study", sort=False)):
            color = "k" if study == "all rows" else COLORS[i % len(COLORS)]
            study_rows = study_rows.sort_values("trial")
            ax.plot(study_rows["trial"], study_rows["value"], "o", ms=3, color=color,
                    label=str(study))
            ax.plot(study_rows["trial"], study_rows["value"].cummax(), "-", lw=1, color=color)
        ax.set_xlabel("trial")
        ax.set_ylabel(f"mean inner {scoring}")
        ax.set_title(family)
        ax.legend(fontsize=6)
    figure.suptitle("Optuna trials (nested CV; lines: best so far)")
    figure.tight_layout()
    return figure


def champion_figure(roc: pd.DataFrame, operating_point: Mapping[str, float],
                    classifier_ms: np.ndarray, pyfunc_ms: np.ndarray, title: str) -> Figure:
    """Left: the champion's out-of-fold ROC with its operating point. Right: histograms of
    the single-step latency from raw series [ms], of the classifier call and of the loaded
    pyfunc on a one-row DataFrame."""
    figure = Figure(figsize=(10, 4))
    left, right = figure.subplots(1, 2)
    left.plot(roc["fpr"], roc["tpr"], label="out-of-fold ROC")
    left.plot([1 - operating_point["specificity"]], [operating_point["recall"]], "o",
              color="C3", label=f"threshold {operating_point['threshold']:.3g}: specificity "
              f"{operating_point['specificity']:.3f}, recall {operating_point['recall']:.3f}")
    left.plot([0, 1], [0, 1], ":", color="grey")
    left.set_xlabel("false-positive rate (unstable predicted stable)")
    left.set_ylabel("true-positive rate")
    left.legend(loc="lower right", fontsize=8)
    left.set_title(title)
    series = {"classifier (features + compiled forest)": classifier_ms,
              "MLflow pyfunc, one-row DataFrame": pyfunc_ms}
    edges = np.geomspace(min(t.min() for t in series.values()),
                         max(t.max() for t in series.values()), 60)
    for label, times in series.items():
        right.hist(times, bins=edges, alpha=0.7,
                   label=f"{label}: p50 {np.percentile(times, 50):.3f}, "
                   f"p99 {np.percentile(times, 99):.3f} ms")
    right.set_xscale("log")
    right.set_xlabel("single-step prediction from raw series [ms]")
    right.set_ylabel("calls")
    right.legend(fontsize=8)
    right.set_title("In-process latency")
    return figure
