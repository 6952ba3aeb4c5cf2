"""The report's section "Off the grid": every classifier on the held-out continuous states
beside its out-of-fold figure, the served champion's refusals and visible falls, and the
champion's family under random and grouped cross-validation with the neighbour leak of each
(the holdout_score and cv_groups stages, docs/holdout.md). The figure sets each model's
out-of-fold ROC AUC against its held-out one, with their bootstrap 95% intervals; a model on
the diagonal holds off the grid as well as on it.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import matplotlib

matplotlib.use("Agg")

from matplotlib.figure import Figure  # noqa: E402

from step_viability.report.figures import COLORS  # noqa: E402

FIGURE = "offgrid_roc_auc.png"
CHAMPION = "champion"
FINDINGS_METRICS = ("roc_auc", "roc_auc_ci95", "balanced_accuracy", "balanced_accuracy_ci95",
                    "specificity", "specificity_ci95", "recall", "recall_ci95", "threshold",
                    "n", "n_stable", "n_unstable")


def _num(value: float | None, digits: int = 4) -> str:
    return "—" if value is None else f"{value:.{digits}f}"


def _interval(values: list[float] | None, digits: int = 4) -> str:
    return "" if values is None else f" [{values[0]:.{digits}f}, {values[1]:.{digits}f}]"


def _with_interval(record: Mapping[str, Any] | None, name: str) -> str:
    if record is None:
        return "—"
    return _num(record[name]) + _interval(record.get(f"{name}_ci95"))


def _signed(value: float | None) -> str:
    return "—" if value is None else f"{value:+.4f}"


def _percent(value: float | None) -> str:
    return "—" if value is None else f"{100 * value:.1f}%"


def _percent_interval(values: list[float] | None) -> str:
    return "" if values is None else f" [{_percent(values[0])}, {_percent(values[1])}]"


def _table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return "\n".join(lines + ["| " + " | ".join(row) + " |" for row in rows])


def _causes(causes: Mapping[str, int] | None) -> str:
    if not causes:
        return "no causes in the labels"
    return ", ".join(f"{name}: {count}" for name, count in causes.items())


def offgrid_figure(scores: Mapping[str, Any]) -> Figure:
    """Out-of-fold against held-out ROC AUC per model, with both 95% intervals as error
    bars and the diagonal (no loss off the grid)."""
    figure = Figure(figsize=(6.0, 5.6))
    ax = figure.subplots()
    models = {name: r for name, r in scores["models"].items() if r["holdout"] is not None}
    lows = [min(r["oof"]["roc_auc_ci95"][0], r["holdout"]["roc_auc_ci95"][0])
            for r in models.values()]
    low = max(0.0, min(lows, default=0.5) - 0.02)
    ax.plot([low, 1.0], [low, 1.0], ls="--", color="0.6", lw=0.8, label="held-out = out-of-fold")
    # the champion last, on top: it often shares its point with the arm it was picked from
    order = sorted(models, key=lambda name: name == CHAMPION)
    for color, name in zip(COLORS * 2, order, strict=False):
        record, champion = models[name], name == CHAMPION
        x, y = record["oof"]["roc_auc"], record["holdout"]["roc_auc"]
        (xl, xh), (yl, yh) = record["oof"]["roc_auc_ci95"], record["holdout"]["roc_auc_ci95"]
        ax.errorbar([x], [y], xerr=[[x - xl], [xh - x]], yerr=[[y - yl], [yh - y]],
                    fmt="D" if champion else "o", color="black" if champion else color,
                    mfc="none" if champion else color, ms=9 if champion else 5, capsize=2,
                    lw=1, zorder=3 if champion else 2, label=name)
    ax.set_xlim(low, 1.0)
    ax.set_ylim(low, 1.0)
    ax.set_aspect("equal")
    ax.set_xlabel("out-of-fold ROC AUC (balanced grid steps)")
    ax.set_ylabel("held-out ROC AUC (continuous states)")
    if not models:
        ax.text(0.5 * (low + 1.0), 0.5 * (low + 1.0), "held-out set with one class only:\n"
                "no held-out ROC AUC", ha="center", va="center", fontsize=8)
    ax.legend(loc="lower right", fontsize=7)
    ax.set_title("Off the grid: ROC AUC with 95% bootstrap intervals")
    figure.tight_layout()
    return figure


def offgrid_findings(scores: Mapping[str, Any] | None,
                     cv_groups: Mapping[str, Any] | None) -> dict[str, Any] | None:
    """The ``holdout`` figures of findings.json: the states (how many, their labels and
    causes, those scored and set apart), per model the out-of-fold, held-out and
    class-balanced figures, the refusals, and per CV scheme its leak and ROC AUCs."""
    if scores is None:
        return None
    out = {key: scores[key] for key in ("n_labelled", "counts", "unstable_causes",
                                        "evaluated", "champion", "visible_falls", "refusals",
                                        "grid_refusals")}
    out["models"] = {name: {part: None if record[part] is None else
                            {m: record[part][m] for m in FINDINGS_METRICS}
                            for part in ("oof", "holdout", "holdout_balanced")}
                     | {"delta_roc_auc": record["delta_roc_auc"]}
                     for name, record in scores["models"].items()}
    if cv_groups is not None:
        out["cv_groups"] = {
            "family": cv_groups["family"], "champion": cv_groups["champion"],
            "schemes": {scheme: {"n_groups": r["n_groups"], "leak": r["leak"],
                                 "roc_auc": {name: m["roc_auc"] for name, m in
                                             r["models"].items()},
                                 "roc_auc_ci95": {name: m["roc_auc_ci95"] for name, m in
                                                  r["models"].items()}}
                        for scheme, r in cv_groups["schemes"].items()}}
    return out


def cv_groups_text(cv_groups: Mapping[str, Any]) -> list[str]:
    """The subsection on grouped against random cross-validation."""
    schemes = cv_groups["schemes"]
    names = list(next(iter(schemes.values()))["models"])
    rows = []
    for scheme in sorted(schemes, key=lambda s: s != "none"):  # random CV first
        result = schemes[scheme]
        leak = result["leak"]
        rows.append([f"`{scheme}`" + (" (active)" if scheme == cv_groups["active"] else ""),
                     str(result["n_groups"]),
                     _percent(leak["share_with_neighbour_in_training"]),
                     _percent(leak["share_with_neighbour"]),
                     *(_with_interval(result["models"][name], "roc_auc") for name in names)])
    label = {cv_groups["family"]: f"{cv_groups['family']} (all features)",
             CHAMPION: f"{cv_groups['champion']} (its deployed features)",
             "initial": "initial-state baseline"}
    return [
        "### Grouped against random cross-validation", "",
        f"The champion's family (`{cv_groups['family']}`) under each `cv.groups` scheme, "
        f"{cv_groups['n_splits']} folds and the same seed: `none` is the stratified split "
        "every other figure uses; `posture` keeps every speed of one posture in one fold; "
        f"`block` keeps cubes of {cv_groups['block_size']} lattice steps a side (nine "
        "coordinates) together. No split keeps every pair of grid neighbours (one lattice "
        "step in one coordinate) together, so the table measures the leak: the share of "
        "test steps with a grid neighbour in their training folds, beside the share with "
        "a neighbour anywhere among the balanced steps (its ceiling). The champion's "
        "features are its deployed top-k, chosen on all rows, fixed under every scheme.", "",
        _table(["scheme", "groups", "neighbour in training folds", "any neighbour",
                *(f"{label.get(name, name)} ROC AUC [95%]" for name in names)], rows), "",
    ]


def offgrid_section(scores: Mapping[str, Any] | None,
                    cv_groups: Mapping[str, Any] | None) -> str:
    """The Markdown section (module docstring); says so when the stages did not run."""
    heading = "## Off the grid: held-out continuous states (not in the paper)"
    if scores is None:
        return (f"{heading}\n\nNot available: the holdout_score stage has not run "
                "(docs/holdout.md).\n")
    counts, evaluated = scores["counts"], scores["evaluated"]
    falls, refusals, grid = scores["visible_falls"], scores["refusals"], scores["grid_refusals"]
    champion = scores["champion"]
    rows = []
    for name, record in scores["models"].items():
        oof, held, balanced = record["oof"], record["holdout"], record["holdout_balanced"]
        rows.append([f"**{name}**" if name == CHAMPION else name,
                     _with_interval(oof, "roc_auc"), _with_interval(held, "roc_auc"),
                     _signed(record["delta_roc_auc"]), _with_interval(balanced, "roc_auc"),
                     _with_interval(oof, "balanced_accuracy"),
                     _with_interval(held, "balanced_accuracy"),
                     _with_interval(held, "specificity"), _with_interval(held, "recall")])
    fall_text = ("The served champion applies no visible-fall rule, so no step is set apart "
                 "as a visible fall." if not falls.get("rule_served", True) else
                 f"{falls['n']} held-out steps visibly fall (the served rule answers them "
                 f"`stable: false`: {falls['n_unstable']} are labelled unstable, "
                 f"{falls['n_stable']} stable, a rule accuracy of "
                 f"{_percent(falls['rule_accuracy'])}"
                 f"{_percent_interval(falls['rule_accuracy_ci95'])}); they are counted apart."
                 if falls["n"] else "No held-out step visibly falls (the served rule answers "
                 "none).")
    text = [
        heading, "",
        f"{scores['n_labelled']} continuous initial states between the grid points, drawn "
        "uniformly from the region the grid discretises, inside its hull, through the pool's "
        "filters, and labelled by the same PSV (docs/holdout.md): "
        f"{counts['stable']} stable, {counts['unstable']} unstable "
        f"({_causes(scores['unstable_causes'])}), {counts['failed']} failed. {fall_text} "
        f"The other {evaluated['n']} ({evaluated['n_stable']} stable, "
        f"{evaluated['n_unstable']} unstable) are scored by every model"
        + (f"; {evaluated['excluded_undefined_features']} more have a feature that some "
           "model cannot compute" if evaluated["excluded_undefined_features"] else "")
        + ". No held-out state is in any training table (checked on the states).", "",
        "Each model is scored on them as labelled and on a class-balanced resample (the "
        "class mix of the balanced training steps), beside its out-of-fold figure on the "
        "balanced grid steps; 95% intervals by the stratified bootstrap "
        f"({scores['bootstrap']['replicates']} replicates). The forests are those the train "
        "stage saved; the top-k and PCA arms of the champion's family are refit on its whole "
        "balanced set; the champion is the served classifier (a step outside its domain "
        "counts as predicted unstable). Balanced accuracy, specificity and recall are those "
        "of every model at the champion's operating point, p_stable > "
        f"{champion['threshold']:.4g}.",
        "",
        _table(["model", "OOF ROC AUC [95%]", "held-out ROC AUC [95%]", "Δ",
                "held-out, balanced ROC AUC [95%]", "OOF balanced accuracy [95%]",
                "held-out balanced accuracy [95%]", "held-out specificity [95%]",
                "held-out recall [95%]"], rows), "",
        f"![Out-of-fold against held-out ROC AUC](figures/{FIGURE})", "",
        "*Out-of-fold against held-out ROC AUC per model (95% intervals)*", "",
        f"**The served model on continuous states.** Of the {refusals['n']} held-out steps "
        f"that do not visibly fall, it refuses {refusals['n_refused']} as out of its domain: "
        f"{_percent(refusals['share'])}{_percent_interval(refusals['share_ci95'])} (target "
        "≤ 1%)" + (f"; bounds: {', '.join(f'{b} ({n})' for b, n in refusals['bounds'].items())}"
                   if refusals["bounds"] else "")
        + f". On the balanced grid steps it refuses {grid['n_refused']} of {grid['n']}. "
        "Answering every decided held-out step as served (rule, domain, forest), it is "
        f"right on {_percent(champion['served_accuracy'])}. Its single-step latency on "
        "held-out against grid steps is a measurement of the machine, not a result: "
        "`benchmarks/holdout_latency.py --json` gives its p50 and p99 on both.", "",
    ]
    if cv_groups is not None:
        text += cv_groups_text(cv_groups)
    return "\n".join(text)
