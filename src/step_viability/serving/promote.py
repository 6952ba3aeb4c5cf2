"""Promote a registered version of the champion model to the serving alias.

    python -m step_viability.serving.promote VERSION [--params params.yaml] [--root .]

Moves ``champion.alias`` (``champion``) of ``champion.model_name`` (``step-viability``) in
the workspace's MLflow store to ``VERSION``: the explicit promotion of a version that a DVC
experiment registered (experiments never move the alias themselves, docs/serving.md).
Prints the version's model URI, its experiment and the params it changed.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

from mlflow import MlflowClient
from mlflow.entities.model_registry import ModelVersion
from mlflow.exceptions import MlflowException

from step_viability.config import load_stage_params
from step_viability.tracking.runs import EXPERIMENT_NAME_TAG
from step_viability.tracking.store import tracking_uri


def promote(client: MlflowClient, name: str, alias: str, version: int) -> ModelVersion:
    """Point ``alias`` of the registered model ``name`` at ``version`` (which must exist)."""
    found = client.get_model_version(name, str(version))
    client.set_registered_model_alias(name, alias, found.version)
    return client.get_model_version(name, found.version)


def main(argv: Sequence[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("version", type=int)
    parser.add_argument("--params", type=Path, default=Path("params.yaml"))
    parser.add_argument("--root", type=Path, default=Path("."))
    args = parser.parse_args(argv)
    settings = load_stage_params(args.params).champion
    client = MlflowClient(tracking_uri=tracking_uri(args.root))
    try:
        version = promote(client, settings.model_name, settings.alias, args.version)
    except MlflowException as error:
        parser.exit(2, f"error: cannot promote version {args.version} of "
                       f"{settings.model_name}: {error.message}\n")
    print(f"models:/{version.name}@{settings.alias} = version {version.version} "
          f"(experiment {version.tags.get(EXPERIMENT_NAME_TAG, 'none')}, params changed: "
          f"{version.tags.get('params_changed') or 'none'})")


if __name__ == "__main__":
    main()
