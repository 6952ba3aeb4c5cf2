"""Stage profile: the active profile and its results directory, checked before any stage runs.

    python stages/profile.py

Validates params.yaml and writes data/profile.json (the profile's name, its results directory
``reports`` and its scale). Every other stage depends on it through the conditions stage, so
DVC runs it first. A run with a mismatched ``reports`` (``-S profile=paper`` without
``-S reports=reports/paper``) therefore stops here, naming the parameter, before DVC removes
any output of the stages that write under ``reports``. For the same reason it is the one stage
without an MLflow run: a run record would be an output under ``reports``.
"""

from __future__ import annotations

from collections.abc import Sequence

from step_viability.command_line import stage_parser
from step_viability.config import load_stage_params
from step_viability.workspace import write_json


def main(argv: Sequence[str] | None = None) -> None:
    parser = stage_parser(__doc__, n_jobs_help=None)
    args = parser.parse_args(argv)
    params = load_stage_params(args.params)
    layout = params.layout(args.root)
    write_json({"profile": params.profile, **params.active_profile.model_dump(mode="json")},
               layout.profile_record)
    print(f"profile {params.profile}: results in {params.reports.as_posix()}/")


if __name__ == "__main__":
    main()
