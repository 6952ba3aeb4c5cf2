"""The paper's published numbers (Igual et al., Sensors 2024, 24(22), 7107), transcribed
once so the report can set this project's results beside them.

Table 2 (section 3.1): the full-feature forests of the three families and the baseline on
the initial condition. Table 3 (section 3.3): forests on the top-5 features of each
importance method, and PCA-5, per family. The paper's Table 3 prints the same MDI, Perm. and
ET columns for all three families (see :func:`repeated_table3_arms`); it is transcribed as
printed. Arm names follow ``step_viability.modeling``: ``mdi``, ``permutation``,
``extra_trees``, ``pca`` (the paper has no SHAP arm).
"""

from __future__ import annotations

from step_viability.dataset.label_run import PAPER_STABLE_FRACTION
from step_viability.dataset.pool import PAPER_POOL_SIZE
from step_viability.dataset.steps import PAPER_N_PER_CLASS
from step_viability.modeling.metrics import METRIC_NAMES

__all__ = [
    "PAPER_DOMINANT_SERIES",
    "PAPER_N_PER_CLASS",
    "PAPER_POOL_SIZE",
    "PAPER_STABLE_FRACTION",
    "TABLE2",
    "TABLE3",
    "repeated_table3_arms",
]

# Section 3.2: "the time series that contain more information ... is the trunk inclination
# Q3 ... [with] the advanced features, the horizontal location of the swing leg PSW_x also
# becomes very important."
PAPER_DOMINANT_SERIES: tuple[str, ...] = ("Q3", "PSW_x")


def _columns(values: tuple[float, ...]) -> dict[str, float]:
    """The 8 values of one Table column, in the paper's row order (= ``METRIC_NAMES``)."""
    return dict(zip(METRIC_NAMES, values, strict=True))


# Rows: balanced accuracy, precision, recall, F1, specificity, NPV, ROC AUC, average precision.
TABLE2: dict[str, dict[str, float]] = {
    "statistical": _columns((0.8838, 0.8834, 0.8842, 0.8838, 0.8832, 0.8841, 0.9526, 0.9532)),
    "temporal": _columns((0.8795, 0.8845, 0.8730, 0.8787, 0.8860, 0.8746, 0.9502, 0.9517)),
    "advanced": _columns((0.8790, 0.8828, 0.8740, 0.8784, 0.8840, 0.8752, 0.9552, 0.9569)),
    "initial": _columns((0.7853, 0.7356, 0.8905, 0.8057, 0.6800, 0.8613, 0.8556, 0.8155)),
}

_TABLE3_MDI = _columns((0.8484, 0.8543, 0.8400, 0.8471, 0.8568, 0.8426, 0.9282, 0.9286))
_TABLE3_PERMUTATION = _columns((0.8550, 0.8538, 0.8568, 0.8553, 0.8533, 0.8562, 0.9316, 0.9306))
_TABLE3_EXTRA_TREES = _columns((0.8566, 0.8672, 0.8423, 0.8545, 0.8710, 0.8467, 0.9321, 0.9343))

TABLE3: dict[str, dict[str, dict[str, float]]] = {
    "statistical": {
        "mdi": _TABLE3_MDI, "permutation": _TABLE3_PERMUTATION, "extra_trees": _TABLE3_EXTRA_TREES,
        "pca": _columns((0.8006, 0.8141, 0.7793, 0.7963, 0.8220, 0.7883, 0.8799, 0.8867)),
    },
    "temporal": {
        "mdi": _TABLE3_MDI, "permutation": _TABLE3_PERMUTATION, "extra_trees": _TABLE3_EXTRA_TREES,
        "pca": _columns((0.7863, 0.7921, 0.7763, 0.7841, 0.7963, 0.7806, 0.8707, 0.8771)),
    },
    "advanced": {
        "mdi": _TABLE3_MDI, "permutation": _TABLE3_PERMUTATION, "extra_trees": _TABLE3_EXTRA_TREES,
        "pca": _columns((0.8014, 0.8011, 0.8018, 0.8014, 0.8010, 0.8016, 0.8891, 0.8910)),
    },
}


def repeated_table3_arms() -> tuple[str, ...]:
    """The Table 3 arms whose eight printed values are identical in every family: as
    printed, MDI, Perm. and ET (three different feature spaces giving the same numbers for
    three different selections, most likely a transcription error); PCA differs."""
    families = list(TABLE3.values())
    return tuple(arm for arm in families[0] if all(f[arm] == families[0][arm] for f in families))
