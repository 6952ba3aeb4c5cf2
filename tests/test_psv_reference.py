"""The labels of a fixed set of states are exactly the recorded ones.

``tests/data/psv_reference.json`` holds, for ``REFERENCE_STATES`` labelled with
``REFERENCE_SETTINGS`` (the cold search on a coarse mesh), every deterministic figure of the
outcome and a SHA-256 of its plan. A refactoring of the labeller must leave them
byte-identical; a deliberate change of what a label means rewrites the file with

    python tests/test_psv_reference.py --write

and the commit shows what moved.
"""

from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from step_viability.dataset.grid import closure_q5
from step_viability.psv.params import PSVParams
from step_viability.robot.parameters import RABBIT

REFERENCE_FILE = Path(__file__).parent / "data" / "psv_reference.json"
REFERENCE_SETTINGS = PSVParams(intervals_per_step=6, refinement_intervals=(12,))


def _state(q1: float, q2: float, q3: float, q4: float, speeds: list[float]) -> list[float]:
    return [q1, q2, q3, q4, closure_q5(q1, q2, q4, RABBIT.l), *speeds]


REFERENCE_STATES: dict[str, list[float]] = {
    "viable": _state(0.0, 0.314, 0.0, 0.0, [-1.0] * 5),
    "falling_forward": _state(-0.942, 0.314, -0.628, 0.0, [-6.0] * 5),
    "regression_2331927": [-0.628, 1.256, -0.314, -0.942, -1.011, -6, -9, -3, -9, -9],
    "regression_3022646": [-0.314, 0.314, 0, 0, -0.446, -3, -3, -6, -15, -6],
    "grid_a": _state(-0.314, 0.628, -0.314, -0.314, [-3.0, -6.0, -3.0, -6.0, -3.0]),
    "grid_b": _state(-0.628, 0.0, -0.942, -0.314, [-6.0, -9.0, -6.0, -12.0, -9.0]),
    "fast": _state(-0.314, 0.314, -0.314, 0.0, [-9.0, -12.0, -6.0, -12.0, -9.0]),
}


def reference_record(settings: PSVParams, s1: list[float]) -> dict[str, Any]:
    """Every deterministic figure of the outcome of ``s1`` and the SHA-256 of its plan."""
    from step_viability.psv.search import label_state

    outcome = label_state(settings, np.array(s1, dtype=float))
    record = {key: value for key, value in outcome.record().items() if key != "wall_time_s"}
    record = {key: None if isinstance(value, float) and np.isnan(value) else value
              for key, value in record.items()}
    digest = hashlib.sha256()
    for name in sorted(outcome.solution or {}):
        digest.update(name.encode())
        digest.update(np.ascontiguousarray(outcome.solution[name], dtype=np.float64).tobytes())
    record["plan_sha256"] = digest.hexdigest() if outcome.solution is not None else None
    return record


@pytest.mark.parametrize("name", sorted(REFERENCE_STATES))
def test_the_label_of_a_reference_state_is_the_recorded_one(name):
    expected = json.loads(REFERENCE_FILE.read_text())["records"][name]
    assert reference_record(REFERENCE_SETTINGS, REFERENCE_STATES[name]) == expected


if __name__ == "__main__" and sys.argv[1:] == ["--write"]:
    records = {name: reference_record(REFERENCE_SETTINGS, s1)
               for name, s1 in sorted(REFERENCE_STATES.items())}
    REFERENCE_FILE.write_text(json.dumps({"settings": REFERENCE_SETTINGS.model_dump(mode="json"),
                                          "records": records}, indent=1) + "\n")
