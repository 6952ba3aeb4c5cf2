"""Random-forest classifiers of step viability: cross-validation, the paper's metrics, four
feature-importance methods, top-k / PCA-k ablations and nested-CV tuning (``docs/modeling.md``).

Results are plain dataclasses and DataFrames for the stages to write and the report to plot;
nothing here logs, tracks or draws. ``modeling.design`` reads the design matrices (and holds
their rule for non-finite values), ``modeling.results`` reads the stages' result files back.
Import the modules themselves: this file imports nothing, so reading the parameters does not
load scikit-learn or Optuna.
"""
