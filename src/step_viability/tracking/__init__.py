"""MLflow tracking for the pipeline (see ``docs/tracking.md``): the SQLite store at the
repository root, a parent run per pipeline execution, a child run per stage, nested runs
below, and the run-id record each stage leaves as a DVC output. Import the modules
themselves: this file imports nothing."""
