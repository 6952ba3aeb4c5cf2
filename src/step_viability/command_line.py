"""The command line every stage shares: ``--params``, ``--root`` and, where the stage takes
them, ``--n-jobs`` and ``--family`` (:func:`stage_parser`), and the check of a family name
against ``features.families`` (:func:`checked_family`), and a stage's progress bar
(:func:`stage_progress`). Standard library only (tqdm is imported when a bar is made)."""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from tqdm import tqdm


def stage_progress(stage: str, total: int, unit: str) -> tqdm:
    """A progress bar on stderr for ``total`` ``unit`` of ``stage`` (a trial, an arm, a
    method), to advance with ``update(1)`` (its postfix names what just finished)."""
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=stage, unit=unit, dynamic_ncols=True)


def stage_parser(doc: str, n_jobs_help: str | None = "forest threads",
                 family_help: str | None = None) -> argparse.ArgumentParser:
    """The arguments of every stage: ``--params``, ``--root`` (the workspace),
    ``--n-jobs`` when ``n_jobs_help`` is given and ``--family`` when ``family_help`` is; the
    description is the first line of ``doc``."""
    parser = argparse.ArgumentParser(description=doc.splitlines()[0])
    parser.add_argument("--params", type=Path, default=Path("params.yaml"))
    parser.add_argument("--root", type=Path, default=Path("."), help="the workspace")
    if n_jobs_help is not None:
        parser.add_argument("--n-jobs", type=int, default=1, help=n_jobs_help)
    if family_help is not None:
        parser.add_argument("--family", required=True, help=family_help)
    return parser


def checked_family(parser: argparse.ArgumentParser, family: str, choices: Sequence[str]) -> str:
    """``family`` when it is one of ``choices`` (the keys of ``features.families``, and for
    the train stage the initial-state baseline ``initial``); else the parser exits naming
    the choices."""
    if family not in choices:
        parser.error(f"--family {family!r}: not one of {list(choices)}")
    return family
