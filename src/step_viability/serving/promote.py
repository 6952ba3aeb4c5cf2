"""Promote a registered version of the champion model to the serving alias.

    python -m step_viability.serving.promote VERSION [--params params.yaml] [--root .]

Moves the alias of the version's profile (``champion.alias``, ``champion``, for the quick
profile; ``champion-<profile>`` for another, ``serving.registry.profile_alias``) of
``champion.model_name`` (``step-viability``) in the workspace's MLflow store to ``VERSION``:
the explicit promotion of a version that a DVC experiment registered (experiments never
move the alias themselves, docs/serving.md). A paper-profile version thus never becomes
``@champion``.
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
from step_viability.paths import DEFAULT_PROFILE
from step_viability.serving.registry import (
    PROFILE_TAG,
    describe_registry,
    model_uri,
    profile_alias,
)
from step_viability.tracking.runs import EXPERIMENT_NAME_TAG
from step_viability.tracking.store import tracking_uri


def promote(client: MlflowClient, name: str, alias: str, version: int) -> tuple[ModelVersion, str]:
    """Point the alias of ``version``'s profile (``alias`` for the default profile) of the
    registered model ``name`` at ``version`` (which must exist); returns it and the alias."""
    found = client.get_model_version(name, str(version))
    profile = found.tags.get(PROFILE_TAG, DEFAULT_PROFILE)
    moved = profile_alias(alias, profile)
    client.set_registered_model_alias(name, moved, found.version)
    return client.get_model_version(name, found.version), moved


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
        version, alias = promote(client, settings.model_name, settings.alias, args.version)
    except MlflowException as error:
        first = error.message.strip().splitlines()[0] if error.message.strip() else "failed"
        parser.exit(2, f"error: cannot promote version {args.version} of "
                       f"{settings.model_name}: {first.rstrip('.')}; "
                       f"{describe_registry(client, settings.model_name)}\n")
    print(f"{model_uri(version.name, alias=alias)} = version {version.version} "
          f"(experiment {version.tags.get(EXPERIMENT_NAME_TAG, 'none')}, params changed: "
          f"{version.tags.get('params_changed') or 'none'})")


if __name__ == "__main__":
    main()
