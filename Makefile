# Entry points, each creating the virtual environment when it is missing:
#   make install create .venv and install the project with its dev extra, nothing else
#   make repro   install, then run the whole DVC pipeline on the default (quick) profile
#   make test    install, then run the test suite
# and make docs-figures, which redraws the figures of docs/ that the code draws.
PYTHON ?= python3
VENV := .venv
BIN := $(CURDIR)/$(VENV)/bin
STAMP := $(VENV)/.installed
# This checkout's src/ first on the path, also in every subprocess (DVC stages, Dask workers):
# a virtual environment copied from another checkout keeps that checkout in its editable-install
# .pth file, and its code must not stand in for this one's.
RUN_ENV := PATH="$(BIN):$$PATH" PYTHONPATH="$(CURDIR)/src" OMP_NUM_THREADS=1

.PHONY: install repro test lint compare docs-figures

# What people compare across experiments (README "Results and runs"): dvc exp show keeps the
# profile, the forest's size, every model's ROC AUC and balanced accuracy, the top-k arms'
# ROC AUC, the champion and its operating point, the pool and the stable fraction, and every
# model's held-out ROC AUC beside its out-of-fold one with the served refusal share (docs/holdout.md).
COMPARE_COLUMNS := Experiment|Created|profile$$|model\.(n_estimators|max_depth)$$|.*:metrics\.(roc_auc|balanced_accuracy)$$|.*metrics\.json:arms\.[a-z_]+\.roc_auc$$|champion$$|operating_point\.(roc_auc|threshold)$$|stable_fraction$$|pool_size$$|holdout\.models\.[^.]+\.(roc_auc|oof_roc_auc)$$|holdout\.refusal_share$$

$(STAMP): pyproject.toml
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install --quiet --upgrade pip
	$(BIN)/python -m pip install --quiet -e '.[dev]'
	touch $(STAMP)

install: $(STAMP)

repro: $(STAMP)
	$(RUN_ENV) $(BIN)/dvc repro

# Two pytest workers, one test file each at a time (a file's module fixtures are built once):
# CI has two cores, and most tests keep one busy while waiting on a subprocess or a server.
test: $(STAMP)
	$(RUN_ENV) $(BIN)/python -m pytest -n 2 --dist loadfile

lint: $(STAMP)
	$(BIN)/ruff check src stages tests benchmarks

compare: $(STAMP)
	$(BIN)/dvc exp show --drop '.*' --keep '$(COMPARE_COLUMNS)' $(ARGS)

docs-figures: $(STAMP)
	$(BIN)/python -m step_viability.report.docs_figures --out docs/figures
