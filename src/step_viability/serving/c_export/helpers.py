"""The C runtime of the export: helper functions in ``runtime/<name>.c`` (package data, plain
C99), copied into ``<name>.c`` only when a feature needs them.

Each file holds ``static`` definitions and relies on the standard headers the generated
source includes before it (:data:`INCLUDES`) and on the helpers it requires
(:data:`REQUIRES`, whose order is the order they are emitted in: a helper after those it
calls). ``tests/test_embedded.py`` compiles every file with only its requirements in front
of it, so a missing entry is found there.
"""

from __future__ import annotations

from collections.abc import Mapping
from importlib import resources
from typing import NamedTuple

REQUIRES: dict[str, tuple[str, ...]] = {
    "np_sum": (),
    "np_var": ("np_sum",),
    "row_deviations": (),
    "fit_slope": (),
    "min_max": (),
    "all_equal": (),
    "window_sizes": (),
    "find": (),
    "select": (),
    "mul_div": (),
    "ratio": (),
    "squared_threshold": (),
    "remove_projections": (),
    "polynomial_basis": ("remove_projections",),
    "expected_rs": ("np_sum",),
}
"""Every runtime helper (``runtime/<name>.c``) and the helpers it calls, in emission order."""

INCLUDES = ("float.h", "math.h", "stdint.h", "stdlib.h", "string.h")
"""The standard headers ``<name>.c`` includes, before the helpers."""
RUNTIME = "runtime"


class Helper(NamedTuple):
    """A runtime helper: the helpers it ``requires`` and its ``code`` as emitted (the file
    after a blank line)."""

    requires: tuple[str, ...]
    code: str


def _load() -> dict[str, Helper]:
    directory = resources.files(__package__).joinpath(RUNTIME)
    files = {entry.name.removesuffix(".c") for entry in directory.iterdir()
             if entry.name.endswith(".c")}
    if files != set(REQUIRES):
        raise RuntimeError(f"{directory}: the files {sorted(files)} are not the helpers of "
                           f"REQUIRES {sorted(REQUIRES)}")
    order = list(REQUIRES)
    for name, requires in REQUIRES.items():
        late = [r for r in requires if r not in order[:order.index(name)]]
        if late:
            raise RuntimeError(f"helper {name!r} requires {late}, which REQUIRES lists after it")
    return {name: Helper(requires, "\n" + directory.joinpath(f"{name}.c").read_text())
            for name, requires in REQUIRES.items()}


HELPERS: dict[str, Helper] = _load()


def helpers_with_dependencies(helpers: set[str],
                              table: Mapping[str, tuple[tuple[str, ...], str]] | None = None
                              ) -> set[str]:
    """``helpers`` and every C helper they depend on, at any depth (``table``: the helpers'
    dependencies and code, :data:`HELPERS` by default)."""
    table = HELPERS if table is None else table
    needed: set[str] = set()
    pending = list(helpers)
    while pending:
        helper = pending.pop()
        if helper not in needed:
            needed.add(helper)
            pending.extend(table[helper][0])
    return needed


def helper_code(helpers: set[str]) -> list[str]:
    """The code of ``helpers`` and their dependencies, in emission order."""
    needed = helpers_with_dependencies(helpers)
    return [helper.code for name, helper in HELPERS.items() if name in needed]
