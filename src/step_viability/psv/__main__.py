"""Label one initial state with the PSV criterion and print the outcome and its certificate.

    python -m step_viability.psv Q1 Q2 Q3 Q4 Q5 dQ1 dQ2 dQ3 dQ4 dQ5 [--json] [--params PATH]
                                 [--library PATH | --cold]

The state is S1 right after a heel strike, in this project's sign convention (docs/robot.md:
absolute link angles from the upward vertical, counter-clockwise positive, rad and rad/s).
The solver settings are the ``psv`` section of ``params.yaml`` (``--params``); the exit
status is 0 for every outcome (stable, unstable or failed) and 2 for bad input. When
``psv.warm_start_library`` is set, the search starts from the library of ``--library``
(default ``data/psv_library.parquet``, the library stage's output), as the label stage does.
``--cold`` searches without the library (``psv.params.cold_search``: the cold starts, as the
library's own states are labelled), so a fresh clone labels a state with no ``data/``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from step_viability.config import load_stage_params
from step_viability.dataset.schema import STATE_COLUMNS


def _state(parser: argparse.ArgumentParser, texts: Sequence[str]) -> np.ndarray:
    """S1 from the 10 numbers of the command line; a parser error (exit 2) that says what is
    wrong otherwise."""
    expected = f"expects {len(STATE_COLUMNS)} numbers: {' '.join(STATE_COLUMNS)}"
    if len(texts) != len(STATE_COLUMNS):
        parser.error(f"{expected}; got {len(texts)}")
    values = []
    for name, text in zip(STATE_COLUMNS, texts, strict=True):
        try:
            value = float(text)
        except ValueError:
            parser.error(f"{name}: not a number: {text!r}")
        if not math.isfinite(value):
            parser.error(f"{name}: not a finite number: {text!r}")
        values.append(value)
    return np.array(values)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m step_viability.psv",
                                     description=__doc__.splitlines()[0])
    # nargs="*": a wrong count is answered by _state, not by argparse's "required: S1"
    parser.add_argument("state", nargs="*", metavar="S1",
                        help=f"{len(STATE_COLUMNS)} numbers: {' '.join(STATE_COLUMNS)}")
    parser.add_argument("--json", action="store_true", help="print the outcome as JSON")
    parser.add_argument("--params", type=Path, default=Path("params.yaml"))
    parser.add_argument("--library", type=Path, default=None,
                        help="the warm-start library (used when psv.warm_start_library is set; "
                             "default: the library stage's output)")
    parser.add_argument("--cold", action="store_true",
                        help="search from the cold starts, without the library (no data/ "
                             "needed; docs/psv.md says how often both searches agree)")
    args = parser.parse_args(argv)  # -0.314 is a value: the parser has no numeric options
    state = _state(parser, args.state)
    if args.cold and args.library is not None:
        parser.error("--cold searches without a library: drop --library")
    params = load_stage_params(args.params)
    settings = params.psv
    if args.cold:
        from step_viability.psv.params import cold_search

        settings, library = cold_search(settings), None
    else:
        from step_viability.dataset.labelling import library_for

        try:
            library = library_for(settings, args.library or params.layout(Path(".")).plan_library)
        except (FileNotFoundError, ValueError) as error:
            parser.error(f"{error} (or --cold: the search without the library)")

    from step_viability.psv.backend import resolve_backend
    from step_viability.psv.search import label_state

    outcome = label_state(settings, state, library=library)
    record = {"S1": dict(zip(STATE_COLUMNS, state.tolist(), strict=True)),
              "search": "library" if library is not None else "cold",
              "backend": resolve_backend(), "label": outcome.label,
              **outcome.record()}
    record = {key: None if isinstance(value, float) and math.isnan(value) else value
              for key, value in record.items()}
    if args.json:
        print(json.dumps(record, indent=2))
    else:
        width = max(map(len, record))
        for key, value in record.items():
            shown = f"{value:.6g}" if isinstance(value, float) else value
            print(f"{key:>{width}}: {shown}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
