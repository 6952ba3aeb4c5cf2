"""The text of ``reports/report.md``: this project's dataset, Table 2, importance, Table 3,
tuning, the champion, planned steps and solver time beside the paper's, with the paper's
conclusions checked, as Markdown sections (:func:`render_report`). It formats what
:mod:`step_viability.report.inputs` read and :mod:`step_viability.report.analysis` computed;
the text holds no run ids or times, so equal results give an equal report."""

from __future__ import annotations

from collections import Counter
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import pandas as pd

from step_viability.dataset.fingerprint import FINGERPRINT_KEY
from step_viability.modeling.ablation import PCA_ARM
from step_viability.modeling.params import METRIC_NAMES
from step_viability.modeling.tuning import VERDICTS
from step_viability.paths import DEFAULT_REPORTS
from step_viability.report import offgrid, paper
from step_viability.report.figures import label_of
from step_viability.report.inputs import ReportInputs
from step_viability.report.leakage import PLAN_SERIES

METRIC_LABELS = {"balanced_accuracy": "Balanced accuracy", "precision": "Precision",
                 "recall": "Recall", "f1": "F1 score", "specificity": "Specificity",
                 "npv": "NPV", "roc_auc": "ROC AUC", "average_precision": "Average precision"}
# Table 3's column order (MDI, Perm., ET, PCA), with this project's SHAP arm before PCA.
ARM_ORDER = ("mdi", "permutation", "extra_trees", "shap", PCA_ARM)
ROC_AUC_DIFFERENCE = 0.03  # a difference from the paper the report lists for discussion


def changes_section(inputs: ReportInputs, dominant: Mapping[str, Any]) -> str:
    """This run beside the committed earlier run of ``reports/baseline/``: the labelled
    stable fraction, the ROC AUC of every family and of the baseline, the dominant series."""
    baseline = inputs.baseline
    if baseline is None:
        return ""
    about, labels = baseline["about"], inputs.dataset["labels"]
    rows = []
    if labels and baseline["labels"]:
        rows.append(["stable fraction of the labelled", _percent(baseline["labels"]
                                                                 ["stable_fraction"]),
                     _percent(labels["stable_fraction"]), ""])
    for name in inputs.names:
        before = baseline["metrics"].get(name)
        if before is None:
            continue
        old, new = before["metrics"]["roc_auc"], inputs.metrics(name)["roc_auc"]
        rows.append([f"ROC AUC, {name}", _num(old), _num(new), _signed(new - old)])
    old_series = [s["series"] for s in (baseline["findings"] or {}).get(
        "dominant_series", {}).get("overall", [])[:2]]
    new_series = [s["series"] for s in dominant["overall"][:2]]
    rows.append(["most informative series (mean over families and methods)",
                 ", then ".join(old_series), ", then ".join(new_series), ""])
    return "\n".join([
        f"## {about.get('heading', 'What changed since the earlier labels')}", "",
        f"The earlier run (commit `{about['commit']}`): labels from {about['labels']}; "
        f"sampling: {about['sampling']}. This run: certificate labels (docs/psv.md) on the "
        "calibrated pool (docs/calibration.md), sampled as `params.yaml` says.", "",
        _table(["quantity", "earlier", "this run", "change"], rows), ""])


def _table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(cell) for cell in row) + " |" for row in rows]
    return "\n".join(lines)


def _num(value: float | None, digits: int = 4) -> str:
    return "—" if value is None or (isinstance(value, float) and np.isnan(value)) \
        else f"{value:.{digits}f}"


def _signed(value: float) -> str:
    return f"{value:+.4f}"


def _percent(value: float | None) -> str:
    return "—" if value is None else f"{100 * value:.1f}%"


def _image(file_name: str, caption: str) -> str:
    return f"![{caption}](figures/{file_name})\n\n*{caption}*"


def arm_order(arms: Sequence[str]) -> list[str]:
    known = [arm for arm in ARM_ORDER if arm in arms]
    return known + [arm for arm in arms if arm not in ARM_ORDER]


def _verdict(comparison: Mapping[str, Any], subject: str, reference: str) -> str:
    verb = "beats" if comparison["beats"] else "does **not** beat"
    return (f"{subject} {verb} {reference}: ROC AUC {comparison['roc_auc']:.4f} vs "
            f"{comparison['reference_roc_auc']:.4f} ({_signed(comparison['delta_roc_auc'])}), "
            f"balanced accuracy {comparison['balanced_accuracy']:.4f} vs "
            f"{comparison['reference_balanced_accuracy']:.4f} "
            f"({_signed(comparison['delta_balanced_accuracy'])}); higher on "
            f"{comparison['n_metrics_higher']} of {len(METRIC_NAMES)} metrics.")


def labeller_line(subject: str, recorded: str | None, current: str | None) -> str:
    """Whether ``subject``, a hand-run label-quality benchmark, measured today's labeller: its
    ``recorded`` label fingerprint against the ``current`` one (``None``: not known here,
    as without the warm-start library file)."""
    if recorded is None:
        return f"{subject} does not record which labeller it measured."
    if current is None:
        return (f"{subject} was measured on the labeller with fingerprint `{recorded[:12]}`; "
                "the current labeller's fingerprint is not known here.")
    if recorded == current:
        return f"{subject} was measured on the current labeller."
    return (f"{subject} was measured on an earlier labeller (fingerprint `{recorded[:12]}`; "
            f"the current one is `{current[:12]}`).")


def conclusions_section(result: Mapping[str, Any], k: int) -> str:
    """The paper's three conclusions, each answered yes or no with the numbers behind it."""
    baseline = result["families_vs_baseline"]
    top_k = result["top_k_vs_pca"]
    dominant = result["dominant_series"]
    pairs = [(f, a, c) for f, arms in top_k.items() for a, c in arms.items()]
    losers = [f"{f}/{label_of(a)} ({_signed(c['delta_roc_auc'])})" for f, a, c in pairs
              if not c["beats"]]
    deltas = [c["delta_roc_auc"] for _, _, c in pairs]
    rows = [
        ["Every family beats the initial-condition baseline",
         _yes(all(c["beats"] for c in baseline.values())),
         "; ".join(f"{name}: ROC AUC {c['roc_auc']:.4f} vs {c['reference_roc_auc']:.4f} "
                   f"({_signed(c['delta_roc_auc'])})" for name, c in baseline.items())],
        [f"Top-{k} features beat PCA-{k}", _yes(not losers),
         f"{len(pairs) - len(losers)} of {len(pairs)} (family, method) pairs; ROC AUC gain "
         f"{_signed(min(deltas))} to {_signed(max(deltas))}"
         + (f"; not: {', '.join(losers)}" if losers else "")],
        [f"{' then '.join(dominant['paper'])} are the most informative series",
         _yes(dominant["top_two_match_paper"]),
         "ours: " + ", then ".join(f"{e['series']} ({e['mean_percent']:.1f}%)"
                                   for e in dominant["overall"][:2])
         + ("" if dominant["first_matches_paper"] else
            f"; the paper's first, {dominant['paper'][0]}, is not ours")],
    ]
    return "\n".join(["## The paper's three conclusions, checked", "",
                      _table(["conclusion", "holds here", "numbers"], rows), ""])


def _yes(holds: bool) -> str:
    return "yes" if holds else "**no**"


def differences_section(inputs: ReportInputs) -> str:
    """Every ROC AUC of Table 2 and Table 3 that differs from the paper's by more than
    ``ROC_AUC_DIFFERENCE``, ours minus the paper's."""
    pairs = [(f"Table 2, {name}", inputs.metrics(name)["roc_auc"],
              paper.TABLE2[name]["roc_auc"]) for name in inputs.names if name in paper.TABLE2]
    pairs += [(f"Table 3, {family} {label_of(arm)}", arms[arm]["roc_auc"],
               paper.TABLE3[family][arm]["roc_auc"])
              for family, arms in inputs.ablation["families"].items()
              for arm in arm_order(list(arms)) if arm in paper.TABLE3.get(family, {})]
    large = [[name, _num(ours), _num(theirs), _signed(ours - theirs)]
             for name, ours, theirs in pairs if abs(ours - theirs) > ROC_AUC_DIFFERENCE]
    text = [f"## ROC AUC differences from the paper larger than {ROC_AUC_DIFFERENCE}", ""]
    if not large:
        return "\n".join([*text, f"None: every ROC AUC is within {ROC_AUC_DIFFERENCE} of "
                          "the paper's.", ""])
    return "\n".join([*text, f"{len(large)} of {len(pairs)} ROC AUCs (the discussion of why: "
                      "docs/paper_profile.md).", "",
                      _table(["result", "ours", "paper", "ours − paper"], large), ""])


def shortcuts_section(trunk_start: Mapping[str, Any], exceedance: Mapping[str, Any],
                      names: Sequence[str]) -> str:
    """Two shortcuts to the label (:mod:`step_viability.report.leakage`): the steps that
    start with the trunk outside ``psv.trunk_range``, with every model's ROC AUC on all
    steps and on the steps that start inside; and the planned series that cross the trunk
    and CoM-height bounds, scored as an untrained classifier."""
    lo, hi = trunk_start["trunk_range"]
    outside = trunk_start["n_outside"]
    beats = trunk_start["families_vs_baseline_inside"]
    rows = [[label_of(name), _num(auc["all"]), _num(auc["inside"]),
             _signed(auc["inside"] - auc["all"])]
            for name in names for auc in [trunk_start["roc_auc"][name]]]
    crossing = [[name, str(c["n"]), _percent(c["share_crossing"]),
                 *(_num(v) for v in c["quantiles"].values())]
                for name, c in exceedance["per_class"].items()]
    quantiles = next(iter(exceedance["per_class"].values()))["quantiles"]
    return "\n".join([
        "## Shortcuts: what gives the label away without the features", "",
        "### Steps that start with the trunk outside the PSV's trunk range", "",
        f"{outside['unstable'] + outside['stable']} of the {trunk_start['n_steps']} steps "
        f"start with the trunk angle S1_Q3 outside psv.trunk_range [{lo:.4f}, {hi:.4f}] rad: "
        f"{outside['unstable']} unstable ({_percent(trunk_start['outside_share_of_unstable'])} "
        f"of the unstable class) and {outside['stable']} stable. The PSV bounds the trunk at "
        "every node but the start, so these steps are stable only if the trunk comes back "
        "within the first interval; a classifier that reads the initial trunk angle scores "
        "them from the initial condition alone. The table scores the same out-of-fold "
        f"predictions again on the {trunk_start['n_inside']} steps that start inside the "
        "range (no model is retrained).", "",
        _table(["model", "ROC AUC, all steps", "ROC AUC, start inside", "difference"], rows),
        "",
        "Every family beats the initial-condition baseline on the steps that start inside: "
        + _yes(all(c["beats"] for c in beats.values())) + " ("
        + "; ".join(f"{name}: ROC AUC {_signed(c['delta_roc_auc'])}, balanced accuracy "
                    f"{_signed(c['delta_balanced_accuracy'])}" for name, c in beats.items())
        + ").", "",
        "### Planned steps whose series cross the PSV's posture bounds", "",
        "An unstable label's planned step is the plan with the least fall slack, so its "
        f"series may show the bound it breaks. e = max(max Q3 − {hi:.4f}, {lo:.4f} − min Q3, "
        f"{exceedance['min_com_height']:.3f} − min CoM_y) measures by how much a planned "
        f"step's {' and '.join(PLAN_SERIES)} cross the trunk and CoM-height bounds (rad or m; "
        "stable plans meet them at the collocation nodes, and may cross slightly between). "
        "Scored as a classifier that was never trained, −e reaches ROC AUC "
        f"{_num(exceedance['roc_auc']['all'])} on all steps and "
        f"{_num(exceedance['roc_auc']['inside'])} on the steps that start inside the trunk "
        "range; the series length alone (the step time T₁, oriented) reaches "
        f"{_num(exceedance['length_roc_auc'])}.", "",
        _table(["class", "steps", "e > 0", *(f"e, {k}" for k in quantiles)], crossing), "",
    ])


def leak_section(leaks: Mapping[str, Any]) -> str:
    """Every model beside the three scores that need no learned feature, with the gaps, and
    the crossing rule (:func:`step_viability.report.leakage.leak_scores`)."""
    scores, bound = leaks["scores"], leaks["max_crossing_roc_auc"]
    outside = leaks["n_balanced_outside_domain"]
    rows = [[label_of(name), _num(m["roc_auc"]),
             *(_signed(m[f"gap_vs_{score}"]) for score in scores)]
            for name, m in leaks["models"].items()]
    return "\n".join([
        "### Every model beside the scores that need no learned feature", "",
        f"The crossing score −e: ROC AUC {_num(scores['crossing'])}; the length-only score: "
        f"{_num(scores['length'])}; the initial-state baseline: "
        f"{_num(scores['initial_state'])}. The benchmark's rule, the crossing score at most "
        f"{bound:.2f} (the planned series do not show the label): "
        + _yes(leaks["crossing_within_rule"]) + ". Balanced steps outside the PSV's domain "
        "at t = 0, checked again on the steps: "
        + ("not recorded" if outside is None else str(outside)) + ".", "",
        _table(["model", "ROC AUC", "− crossing", "− length", "− initial state"], rows), "",
    ])


def dataset_section(inputs: ReportInputs) -> str:
    """Pool size, stable fraction, balance and coverage beside the paper's."""
    conditions, labels, balance = (inputs.dataset[k] for k in ("conditions", "labels",
                                                               "balance"))
    rows = []
    if conditions:
        limits, grid = conditions["step_limits"], conditions["grid"]
        rows.append(["the robot's minimum step time (PSV bound on T₁, T₂) [s]",
                     _num(limits["min_step_time"], 3), "not published",
                     "calibrated (docs/calibration.md)"])
        capture_time = conditions.get("filters", {}).get("capture_step_time")
        if capture_time is not None:
            rows.append(["the point mass's minimum step time (Δt_min of the 3-step filter) [s]",
                         _num(capture_time, 3), "not published",
                         "an optimistic pre-filter (docs/calibration.md)"])
        rows.append(["grid joint-speed range [rad/s]", _num(grid["max_speed"], 1),
                     "not published", "calibrated (docs/calibration.md)"])
        rows.append(["pool (conditions passing the filters)", f"{conditions['pool_size']:,}",
                     f"{paper.PAPER_POOL_SIZE:,}",
                     f"{conditions['pool_size'] / paper.PAPER_POOL_SIZE:.2f}× the paper's"])
    if labels:
        counts = labels["counts"]
        rows.append(["conditions labelled by PSV", f"{labels['n_labelled']:,}",
                     f"{paper.PAPER_POOL_SIZE:,} (the whole pool)",
                     ", ".join(f"{k}: {v}" for k, v in sorted(counts.items()))])
        low, high = labels.get("stable_fraction_ci95") or (None, None)
        interval = f" [{_percent(low)}, {_percent(high)}]" if low is not None else ""
        estimates = labels.get("sampling") in ("uniform", "whole pool")
        rows.append(["stable fraction of the labelled (95% interval)",
                     _percent(labels["stable_fraction"]) + interval,
                     _percent(paper.PAPER_STABLE_FRACTION),
                     ("estimates the pool's (a uniform sample); " if estimates else "")
                     + "failed solves excluded"])
        for cause, share in (labels.get("causes") or {}).items():
            low, high = share["share_ci95"]
            rows.append([f"unstable, cause `{cause}`: share of the decided (95% interval)",
                         f"{_percent(share['share_of_decided'])} [{_percent(low)}, "
                         f"{_percent(high)}]", "not reported",
                         f"{share['n']} labels; "
                         + ("balanced" if share["balanced"] else "not balanced (counted only)")])
    audit = inputs.audit
    if audit:
        kinds = [("unstable", "unstable"), ("stable", "stable")]
        if audit.get("false_step1_rate") is not None:  # audits since causes exist
            kinds.append(("step1", "step1"))
        for kind, base in kinds:
            rate, (low, high) = audit[f"false_{kind}_rate"], audit[f"false_{kind}_rate_ci95"]
            rows.append([f"false-{kind} rate of the labels (label audit, 95% interval)",
                         f"{_percent(rate)} [{_percent(low)}, {_percent(high)}]",
                         "not reported",
                         f"{audit[f'false_{kind}']} of {audit[base]} {base} labels of "
                         f"{audit['n']} uniform pool conditions"])
    if balance:
        short = " (short of the requested " \
                f"{balance['n_per_class_requested']})" if balance["short_of_requested"] else ""
        rows.append(["balanced steps per class", f"{balance['n_per_class']:,}{short}",
                     f"{paper.PAPER_N_PER_CLASS:,}", f"{balance['n_steps']:,} steps"])
        coverage = balance["coverage"]
        covered = [v["grid_values_covered"] for v in coverage.values()
                   if v.get("grid_values_covered") is not None]
        rows.append(["coverage of the pool's grid values (mean over the state variables)",
                     _percent(float(np.mean(covered)) if covered else None),
                     "\"uniform coverage\"",
                     f"max total-variation distance to the pool's marginals "
                     f"{max(v['tv_distance'] for v in coverage.values()):.3f}"])
    missing = [f"`{inputs.reports}/dataset/{k}.json`" for k in ("conditions", "labels", "balance")
               if not inputs.dataset[k]]
    text = ["## Dataset", ""]
    if rows:
        text += [_table(["quantity", "this project", "paper", "note"], rows), ""]
    if audit:
        text += [labeller_line("The label audit (`reports/benchmarks/label_audit.json`)",
                               audit.get(FINGERPRINT_KEY), inputs.label_fingerprint), ""]
    if missing:
        text += [f"Not available: {', '.join(missing)} (the dataset stages did not run here).",
                 ""]
    summaries = [[name, train["data"]["n_rows"], train["data"]["n_stable"],
                  train["data"]["n_features"],
                  ", ".join(f"`{c}` (non-finite in {n})" for c, n in
                            train["data"]["dropped_columns"].items()) or "none"]
                 for name, train in inputs.train.items()]
    text += ["Design matrices (a column non-finite in any row is dropped, rows never are):", "",
             _table(["name", "steps", "stable", "features", "dropped columns"], summaries), ""]
    return "\n".join(text)


def table2_section(inputs: ReportInputs, comparisons: Mapping[str, Mapping[str, Any]]) -> str:
    """Table 2 beside the paper's, the baseline verdicts (``comparisons``:
    :func:`findings.families_vs_baseline`) and Figure 3."""
    header = ["metric"] + [f"{name} {who}" for name in inputs.names for who in ("ours", "paper")]
    rows = [[METRIC_LABELS[m]] + [cell for name in inputs.names for cell in
                                   (_num(inputs.metrics(name)[m]),
                                    _num(paper.TABLE2.get(name, {}).get(m)))]
            for m in METRIC_NAMES]
    verdicts = [f"- {_verdict(c, f'**{name}**', 'the initial-condition baseline')}"
                for name, c in comparisons.items()]
    n_beat = sum(c["beats"] for c in comparisons.values())
    return "\n".join([
        "## Classifiers (paper Table 2, Figure 3)", "",
        "Random forest, stratified 5-fold CV, metrics on the pooled out-of-fold predictions "
        "(stable = positive). Paper values from its Table 2.", "",
        _table(header, rows), "",
        f"**Does every family beat the baseline?** {n_beat} of {len(comparisons)} do "
        "(paper: all three).", "", *verdicts, "",
        _image("roc_families.png", "Out-of-fold ROC curves of the families and the "
                                   "initial-condition baseline (paper Figure 3)"), "",
    ])


def importance_section(inputs: ReportInputs, dominant: Mapping[str, Any]) -> str:
    """Per-series percentages per family and method, the dominant series, Figures 4–5 and the
    SHAP summary."""
    by_series = pd.DataFrame(inputs.importance["by_series"])
    methods = inputs.importance["methods"]
    text = ["## Feature importance (paper Figures 4–5)", "",
            "Percent of each method's importance per series (the features of a series "
            "summed); MDI and Extra Trees on the fold forests' training rows, permutation "
            "(ROC AUC drop) and SHAP on held-out rows.", ""]
    for family in inputs.families:
        rows = by_series[by_series["family"] == family]
        table = rows.pivot_table(index="series", columns="method", values="percent",
                                 aggfunc="sum").reindex(columns=methods).fillna(0.0)
        table = table.loc[table.mean(axis=1).sort_values(ascending=False, kind="stable").index]
        text += [f"**{family}**", "",
                 _table(["series", *map(label_of, methods), "mean"],
                        [[s, *(f"{v:.1f}" for v in r), f"{r.mean():.1f}"]
                         for s, r in table.iterrows()]), ""]
    overall = dominant["overall"]
    ranking = ", ".join(f"{e['series']} ({e['mean_percent']:.1f}%)" for e in overall[:4])
    leaders = "; ".join(
        f"{family}: " + ", ".join(
            f"{label_of(m)} → {per_method[m]['series']} ({per_method[m]['percent']:.0f}%)"
            for m in methods)
        for family, per_method in ((f, dominant["leader_per_method"][f])
                                   for f in inputs.families))
    first = "matches" if dominant["first_matches_paper"] else "does **not** match"
    both = "match" if dominant["top_two_match_paper"] else "do **not** match"
    text += [
        f"**Which series dominate?** Averaged over families and methods: {ranking}. "
        f"The paper names {' then '.join(dominant['paper'])}: our first series {first} its "
        f"first, and our first two {both} its two.", "",
        f"Leading series per family and method: {leaders}.", "",
        _image("importance_by_series.png", "Aggregated importance per series (paper Figure 4)"),
        "", _image("importance_top_features.png",
                   f"Top {inputs.importance['top_k']} features per family and method "
                   "(paper Figure 5)"), "",
        _image("shap_summary.png", "SHAP summary of held-out predictions (not in the paper)"),
        "",
    ]
    return "\n".join(text)


def _selected(arm: Mapping[str, Any]) -> str:
    counts = Counter(feature for fold in arm["features"] for feature in fold)
    n_folds = len(arm["features"])
    return ", ".join(f"`{f}` ({n}/{n_folds})" for f, n in counts.most_common())


def table3_section(inputs: ReportInputs,
                   comparisons: Mapping[str, Mapping[str, Mapping[str, Any]]]) -> str:
    """Table 3 beside the paper's per family, the top-k vs PCA verdicts (``comparisons``:
    :func:`findings.top_k_vs_pca`) and Figure 6."""
    families = inputs.ablation["families"]
    k, selection = inputs.ablation["k"], inputs.ablation["selection"]
    repeated = paper.repeated_table3_arms()
    n_beat = sum(c["beats"] for arms in comparisons.values() for c in arms.values())
    n_all = sum(len(arms) for arms in comparisons.values())
    text = [
        f"## Top-{k} and PCA-{k} classifiers (paper Table 3, Figure 6)", "",
        f"Forests on the top-{k} features of each method and on {k} principal components "
        f"(standardise → PCA → forest, fitted per training split), on the same folds. "
        "The paper's columns are its top-5 and PCA-5 results. "
        f"Selection: `{selection}`"
        + (" — the ranking is recomputed inside each outer training fold, so no held-out "
           "label chooses the features (the paper ranked once on all data, which is "
           "optimistic)." if selection == "nested" else " — one ranking on all rows, as the "
           "paper (optimistic)."), "",
        f"**Note on the paper's Table 3.** Its {', '.join(label_of(a) for a in repeated)} "
        "columns are identical, to four decimals, in all three families, while PCA differs: "
        "three feature spaces giving the same eight numbers for three different selections "
        "is most likely a transcription error (one family's columns repeated). The paper's "
        "values are shown as printed; only one family's can be the real ones.", "",
    ]
    for family in inputs.families:
        arms = families[family]
        arm_names = arm_order(list(arms))
        header = ["metric", *(f"{label_of(a)} {w}" for a in arm_names for w in ("ours", "paper")),
                  "all features ours"]
        paper_arms = paper.TABLE3.get(family, {})
        rows = [[METRIC_LABELS[m],
                 *(c for a in arm_names for c in (_num(arms[a][m]),
                                                   _num(paper_arms.get(a, {}).get(m)))),
                 _num(inputs.metrics(family)[m])] for m in METRIC_NAMES]
        details = inputs.ablation_details[family]
        variance = np.mean(details["pca_explained_variance"])
        text += [f"### {family}", "", _table(header, rows), "",
                 f"PCA-{k} keeps {100 * variance:.1f}% of the standardised variance "
                 "(mean over folds).", ""]
        text += ["- " + _verdict(comparisons[family][arm], f"top-{k} by **{label_of(arm)}**",
                                 f"PCA-{k}") for arm in arm_names if arm != PCA_ARM]
        text += ["", "Features selected (folds choosing each):", ""]
        text += [f"- {label_of(arm)}: {_selected(details['arms'][arm])}"
                 for arm in arm_names if arm != PCA_ARM]
        text += [""]
    text += [f"**Do the top-{k} selections beat PCA-{k}?** {n_beat} of {n_all} "
             "(family, method) pairs do (paper: all of its nine).", "",
             _image("roc_ablation.png", f"Out-of-fold ROC curves of the top-{k} forests, PCA-{k} "
                                        "and all features, per family (paper Figure 6)"), ""]
    return "\n".join(text)


def tuning_section(inputs: ReportInputs) -> str:
    """The nested-CV tuning result against the default forest: per family the gain of the
    tuned procedure on the outer folds with its paired bootstrap interval, and whether
    tuning pays (the interval above 0) or not."""
    tuning = inputs.tuning
    if tuning["skipped"]:
        return ("## Hyper-parameter tuning\n\nSkipped: `tuning.n_trials` is 0 "
                "(set it to run Optuna inside nested CV).\n")
    scoring = tuning["scoring"]
    first = tuning["families"][inputs.families[0]]["gain_over_default"]
    metric = scoring if scoring in first else "roc_auc"
    rows, verdicts = [], {}
    for family in inputs.families:
        result = tuning["families"][family]
        gain = result["gain_over_default"][metric]
        low, high = gain["gain_ci95"]
        params = ", ".join(f"{k}={v:.3g}" if isinstance(v, float) else f"{k}={v}"
                           for k, v in sorted(result["best_params"].items()))
        pruned = sum(bool(trial.get("pruned")) for trial in result["trials"])
        verdicts[family] = gain["verdict"]
        rows.append([family, _num(gain["default"]), _num(gain["tuned"]), _signed(gain["gain"]),
                     f"[{_signed(low)}, {_signed(high)}]", VERDICTS[gain["verdict"]],
                     f"{pruned} of {len(result['trials'])}", params])
    paying = [family for family, verdict in verdicts.items() if verdict == "gain"]
    conclusion = (f"**Does tuning pay?** For {len(paying)} of {len(verdicts)} families "
                  f"({', '.join(paying)}): their interval lies above 0." if paying else
                  f"**Does tuning pay?** No: no family's {metric} interval lies above 0, so "
                  "the default forest (`model`) is as good as the tuned one on these folds.")
    return "\n".join([
        "## Hyper-parameter tuning (not in the paper)", "",
        f"Optuna TPE, {tuning['n_trials']} trials per study (the first "
        f"{tuning['n_startup_trials']} at random), a median pruner over the inner "
        f"{tuning['inner_splits']} folds, inner CV maximising {scoring}, each family with its "
        "own seed. The outer folds are the classifiers' folds, so the tuned forest's "
        "out-of-fold score compares row for row with the default forest's; the interval is a "
        "paired stratified bootstrap of the difference (95%).", "",
        _table(["family", f"default {metric}", f"tuned {metric} (nested)", "gain",
                "gain 95% interval", "verdict", "pruned trials", "best parameters (all rows)"],
               rows), "",
        conclusion, "",
        _image("tuning_trials.png", "Optuna trials per study"), "",
    ])


def champion_section(champion: Mapping[str, Any] | None, served_uri: str,
                     n_shown: int = 8) -> str:
    """The served model (registered as ``served_uri``): the best candidates, the rule's
    choice, its operating point and how many folds chose each of its features
    (docs/serving.md)."""
    heading = "## Champion: the served classifier (not in the paper)"
    if champion is None:
        return f"{heading}\n\nNot available: the register stage has not run.\n"
    point = champion["operating_point"]
    ranked = sorted(champion["candidates"], key=lambda r: -r["roc_auc"])[:n_shown]
    rows = [[("**" + r["candidate"] + "**") if r["champion"] else r["candidate"],
             _num(r["roc_auc"]), r["n_features"], ", ".join(r["sensors"]),
             "yes" if r["eligible"] else "no"] for r in ranked]
    folds = champion["folds_using_each_feature"]
    features = ", ".join(f"`{f}` ({n}/{champion['n_folds']})" for f, n in folds.items())
    return "\n".join([
        heading, "",
        f"Rule `{champion['rule']}`: the highest out-of-fold ROC AUC among the eligible "
        "candidates, ties to fewer sensors. The best candidates:", "",
        _table(["candidate", "OOF ROC AUC", "features", "sensors", "eligible"], rows), "",
        f"Champion **{champion['champion']}**; its features, with the number of outer folds "
        f"whose nested selection chose each: {features}.", "",
        f"Operating point: stable iff p_stable > {point['threshold']:.4g} (the lowest "
        f"threshold with out-of-fold specificity ≥ {point['target_specificity']}): "
        f"specificity {_num(point['specificity'])}, recall {_num(point['recall'])}, precision "
        f"{_num(point['precision'])}, {point['n_false_stable']} unstable steps predicted "
        "stable.", "",
        f"Served as `{served_uri}` (README, *Serve the champion*); its "
        "latency profile is in [serving/latency.json](serving/latency.json) and the registry "
        "tags, its ROC and latency histogram in [serving/champion.png](serving/champion.png), "
        "the C export's check in [serving/embedded.json](serving/embedded.json).", "",
    ])


def steps_section(steps: Mapping[str, Mapping[str, Any]]) -> str:
    """The stick-figure picture of one stable and one unstable planned step."""
    lines = [f"- {title}: condition {info['condition_id']}, PSV margin "
             f"{_num(info['margin'], 4)} m, {info['n_samples']} samples"
             for title, info in steps.items()]
    return "\n".join([
        "## Planned steps", "",
        "The step of each class whose PSV margin is the median of its class (postures at "
        "evenly spaced instants, fainter = earlier; diamonds: the capture point CP_x on the "
        "ground, filled at touchdown).", "", *lines, "",
        _image("planned_steps.png", "One stable and one unstable planned step"), "",
    ])


def solver_time_section(solver_time: Mapping[str, Any] | None, has_figure: bool) -> str:
    """Solver wall-time quantiles of the labelling run, when available."""
    if not solver_time or not solver_time.get("n"):
        return ("## PSV solver time\n\nNot available (`reports/dataset/solver_time.json` "
                "missing or empty).\n")
    quantiles = [[q, f"{solver_time[f'{q}_s']:.3f}"] for q in ("q00", "q10", "q50", "q90",
                                                                "q100")]
    text = ["## PSV solver time", "",
            f"{solver_time['n']:,} solved conditions, mean {solver_time['mean_s']:.3f} s, total "
            f"{solver_time['total_s'] / 3600:.2f} CPU-h (wall time per condition, one "
            "process each).", "", _table(["quantile", "seconds"], quantiles), ""]
    if has_figure:
        text += [_image("solver_time.png", "PSV solve time per condition"), ""]
    return "\n".join(text)


def pipeline_command(inputs: ReportInputs) -> str:
    """The command that regenerates this report: ``dvc repro`` for the default results
    directory, else the experiment run of the profile."""
    if inputs.reports == DEFAULT_REPORTS.as_posix():
        return "dvc repro"
    return f"dvc exp run -S profile={inputs.profile} -S reports={inputs.reports}"


def render_report(inputs: ReportInputs, result: Mapping[str, Any],
                  steps: Mapping[str, Mapping[str, Any]], served_uri: str,
                  has_solver_figure: bool) -> str:
    """The whole of ``report.md``: the heading, then every section in order, from the
    ``inputs``, the findings ``result`` (:func:`~step_viability.report.analysis.report_findings`)
    and the pictured ``steps``; ``served_uri`` is the registry URI of the profile's champion."""
    dominant = result["dominant_series"]
    sections = [
        "# Step viability: this project's results beside the paper's", "",
        f"Profile `{inputs.profile}`. Generated by `{pipeline_command(inputs)}` (stage "
        f"`report`) from the result files under `{inputs.reports}/`; paper: Igual et al., "
        "*Time Series Classification for Predicting Biped Robot Step Viability*, Sensors "
        "2024, 24(22), 7107. MLflow run ids of every stage: "
        f"`{inputs.reports}/runs/*.json`.", "",
        conclusions_section(result, inputs.ablation["k"]),
        dataset_section(inputs), changes_section(inputs, dominant),
        table2_section(inputs, result["families_vs_baseline"]),
        importance_section(inputs, dominant), table3_section(inputs, result["top_k_vs_pca"]),
        differences_section(inputs),
        shortcuts_section(result["trunk_start"], result["plan_exceedance"], inputs.names),
        leak_section(result["leak_scores"]),
        offgrid.offgrid_section(inputs.holdout, inputs.cv_groups),
        tuning_section(inputs), champion_section(inputs.champion, served_uri), steps_section(steps),
        solver_time_section(inputs.dataset["solver_time"], has_solver_figure),
    ]
    return "\n".join(sections).rstrip() + "\n"
