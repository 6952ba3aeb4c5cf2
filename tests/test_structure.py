"""The package's layering, read from its imports (docs/architecture.md): which package may
import which, that the light packages load without the solver, and that no import cycle
exists between modules."""

from __future__ import annotations

import ast
import re
import subprocess
import sys
from pathlib import Path

import pytest

import step_viability

PACKAGE = Path(step_viability.__file__).parent


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imported_modules(path: Path, modules: set[str], top_level: bool = False,
                     name: str | None = None) -> set[str]:
    """The ``modules`` that ``path`` imports: at any depth (a function-level import runs
    when the function does) or, with ``top_level``, the imports that run when the module is
    imported (module level, outside ``if TYPE_CHECKING``), which is what a cycle needs.
    ``from package import submodule`` imports the submodule, not the package's names.
    ``name`` is the module's name for a file outside the package (a stage script)."""
    name = name or module_name(path)
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    tree = ast.parse(path.read_text(), filename=str(path))
    nodes = (ast.walk(tree) if not top_level else
             [n for n in tree.body
              if not (isinstance(n, ast.If) and "TYPE_CHECKING" in ast.unparse(n.test))])
    found: set[str] = set()
    for node in nodes:
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.rsplit(".", node.level - 1)[0] if node.level > 1 else package
                base = f"{anchor}.{base}" if base else anchor
            names = {f"{base}.{alias.name}" for alias in node.names}
            found.update(names & modules)
            if names - modules:
                found.add(base)
    return found & modules


def import_graph(top_level: bool = False) -> dict[str, set[str]]:
    """Module → the ``step_viability`` modules it imports (:func:`imported_modules`)."""
    paths = {module_name(p): p for p in PACKAGE.rglob("*.py")}
    return {name: imported_modules(path, set(paths), top_level) - {name}
            for name, path in paths.items()}


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components with more than one module (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(node: str) -> None:
        index[node] = low[node] = len(index)
        stack.append(node)
        on_stack.add(node)
        for child in sorted(graph[node]):
            if child not in index:
                visit(child)
                low[node] = min(low[node], low[child])
            elif child in on_stack:
                low[node] = min(low[node], index[child])
        if low[node] == index[node]:
            component = []
            while True:
                member = stack.pop()
                on_stack.discard(member)
                component.append(member)
                if member == node:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for node in sorted(graph):
        if node not in index:
            visit(node)
    return found


def package_of(module: str) -> str:
    parts = module.split(".")
    return ".".join(parts[:2])


def test_the_cycle_finder_finds_a_cycle_and_only_cycles() -> None:
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set(), "c": {"b"}}) == []


def test_no_import_cycle_between_modules() -> None:
    assert cycles(import_graph(top_level=True)) == []


# What each package of the library knows nothing of (docs/architecture.md, "Layers"): a
# lower layer never imports a higher one. Command-line entry points (``__main__``) may read
# params.yaml and the dataset's names.
KNOWS_NOTHING_OF = {
    "robot": {"psv", "dataset", "compute", "features", "modeling", "tracking", "report",
              "serving", "config"},
    "psv": {"dataset", "compute", "features", "modeling", "tracking", "report", "serving",
            "config"},
    "compute": {"psv", "robot", "dataset", "features", "modeling", "tracking", "report",
                "serving", "config"},
    "features": {"psv", "robot", "dataset", "compute", "modeling", "tracking", "report",
                 "serving", "config"},
    "dataset": {"features", "modeling", "tracking", "report", "serving", "config"},
    "modeling": {"psv", "robot", "compute", "tracking", "report", "serving", "config"},
    "tracking": {"psv", "robot", "dataset", "compute", "features", "modeling", "report",
                 "serving", "config"},
    "report": {"psv", "compute", "tracking", "serving", "config"},
    "serving": {"psv", "dataset", "compute", "report"},
}


def layer_violations(graph: dict[str, set[str]]) -> list[str]:
    """``module imports target`` for every import that :data:`KNOWS_NOTHING_OF` forbids."""
    def package(module: str) -> str:
        return package_of(module).removeprefix("step_viability.")

    return sorted(f"{module} imports {target}" for module, targets in graph.items()
                  if not module.endswith(".__main__")
                  for target in targets
                  if package(target) in KNOWS_NOTHING_OF.get(package(module), set()))


def test_the_layer_check_sees_a_forbidden_import() -> None:
    graph = {"step_viability.serving.champion": {"step_viability.report.results"},
             "step_viability.psv.__main__": {"step_viability.config"}}
    assert layer_violations(graph) == [
        "step_viability.serving.champion imports step_viability.report.results"]


def test_no_package_imports_a_layer_it_must_know_nothing_of() -> None:
    assert layer_violations(import_graph()) == []


ARCHITECTURE = PACKAGE.parents[1] / "docs" / "architecture.md"
PLUMBING = {"step_viability.stats", "step_viability.section", "step_viability.digest",
            "step_viability.persistence", "step_viability.paths", "step_viability.command_line",
            "step_viability.workspace"}
_PSV = "step_viability.psv."
SEARCH = {f"{_PSV}search", f"{_PSV}starts"}
SOLVERS = {f"{_PSV}{m}" for m in ("problem", "derivatives", "compiled", "backend",
                                  "certificate", "starts", "search")}
EVERYTHING = "everything else"
# The terms of the "knows nothing of" column of docs/architecture.md's module table: the
# modules (a package stands for its modules) and outside packages a module so described
# never imports. EVERYTHING is every module but the plumbing.
TERMS: dict[str, set[str]] = {
    "—": set(),
    EVERYTHING: set(),
    "optimisation": {"step_viability.psv"},
    "the robot": {"step_viability.robot"},
    "the solver": SOLVERS | {f"{_PSV}transcription"},
    "solvers": SOLVERS,
    "how it was built": {f"{_PSV}{m}" for m in ("transcription", "derivatives", "compiled",
                                                "backend")},
    "how they are evaluated": {f"{_PSV}compiled", f"{_PSV}backend"},
    "the search": SEARCH,
    "labels": {"step_viability.dataset", f"{_PSV}search", f"{_PSV}outcome"},
    "I/O": {"step_viability.workspace", "step_viability.paths"},
    "Dask internals": {"dask", "distributed"},
    "Dask": {"dask", "distributed", "step_viability.compute"},
    "PSV": {"step_viability.psv", "step_viability.robot", "step_viability.dataset"},
    "MLflow": {"mlflow", "step_viability.tracking"},
    "the science": {"step_viability.psv", "step_viability.robot", "step_viability.dataset",
                    "step_viability.features", "step_viability.modeling",
                    "step_viability.report", "step_viability.config"},
    "the PSV (plain numbers from the register stage)": {"step_viability.psv",
                                                        "step_viability.config"},
    "the robot's model (parameters only)": {"step_viability.robot.model",
                                            "step_viability.robot.impact", "casadi"},
}


def module_table(text: str) -> list[tuple[list[str], list[str]]]:
    """The rows of the module table of ``text`` (docs/architecture.md): the modules of the
    first column (``psv/params.py`` is ``step_viability.psv.params``, ``compute/`` the
    package) and the terms of the last."""
    rows = []
    for line in text.splitlines():
        cells = [cell.strip() for cell in line.strip().strip("|").split("|")]
        if not line.startswith("| `") or len(cells) < 3:
            continue
        names = [name.removesuffix(".py").rstrip("/").replace("/", ".")
                 for name in re.findall(r"`([\w/]+(?:\.py|/))`", cells[0])]
        rows.append(([f"step_viability.{name}" for name in names],
                     [term.strip() for term in cells[-1].split(", ")]))
    return rows


def within(module: str, names: set[str]) -> bool:
    """Whether ``module`` is one of ``names`` or in a package of them."""
    return any(module == name or module.startswith(f"{name}.") for name in names)


def outside_imports(path: Path) -> set[str]:
    """The top-level names of the packages outside this one that ``path`` imports, at any
    depth."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            found.update(alias.name.partition(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and not node.level and node.module:
            found.add(node.module.partition(".")[0])
    return found - {"step_viability", "__future__"} - set(sys.stdlib_module_names)


def is_entry_point(path: Path) -> bool:
    """A module run with ``python -m``: it may read params.yaml through ``config``."""
    return path.name == "__main__.py" or any(
        isinstance(node, ast.If) and ast.unparse(node.test) == "__name__ == '__main__'"
        for node in ast.parse(path.read_text()).body)


def module_violations(rows: list[tuple[list[str], list[str]]], graph: dict[str, set[str]],
                      outside: dict[str, set[str]],
                      entry_points: set[str]) -> list[str]:
    """``module imports target (term)`` for every import of a module that a term of a row
    covering it forbids; ``target`` is a module of the package or an outside package."""
    found = []
    for module, targets in graph.items():
        for names, terms in rows:
            if not within(module, set(names)):
                continue
            for term in terms:
                forbidden = TERMS[term]
                if term == EVERYTHING:
                    forbidden = {"step_viability"}
                for target in sorted(targets | outside.get(module, set())):
                    allowed = (target in PLUMBING and term == EVERYTHING
                               or target == "step_viability.config" and module in entry_points)
                    if within(target, forbidden) and target != module and not allowed:
                        found.append(f"{module} imports {target} ({term})")
    return sorted(found)


@pytest.fixture(scope="module")
def architecture_rows() -> list[tuple[list[str], list[str]]]:
    return module_table(ARCHITECTURE.read_text())


def test_every_term_of_the_module_table_has_a_meaning(architecture_rows: list) -> None:
    assert sorted({t for _, terms in architecture_rows for t in terms} - set(TERMS)) == []


def test_the_module_table_names_every_module(architecture_rows: list) -> None:
    listed = {name for names, _ in architecture_rows for name in names}
    paths = {module_name(p): p for p in PACKAGE.rglob("*.py") if p.name != "__init__.py"}
    assert sorted(m for m in paths if not within(m, listed)) == []
    assert sorted(listed - set(paths) - {module_name(p) for p in PACKAGE.rglob("__init__.py")}
                  ) == []


def test_no_module_imports_what_the_module_table_says_it_knows_nothing_of(
        architecture_rows: list) -> None:
    paths = {module_name(p): p for p in PACKAGE.rglob("*.py")}
    outside = {name: outside_imports(path) for name, path in paths.items()}
    entry_points = {name for name, path in paths.items() if is_entry_point(path)}
    assert module_violations(architecture_rows, import_graph(), outside, entry_points) == []


def test_the_module_check_sees_a_forbidden_import() -> None:
    text = ("| `serving/registry.py` | registry | the science |\n"
            "| `stats.py`, `paths.py` | plumbing | everything else |\n"
            "| `modeling/` | forests | MLflow, PSV |\n")
    rows = module_table(text)
    assert rows[2] == (["step_viability.modeling"], ["MLflow", "PSV"])
    graph = {"step_viability.serving.registry": {"step_viability.config"},
             "step_viability.serving.promote": {"step_viability.config"},
             "step_viability.stats": {"step_viability.paths", "step_viability.robot"},
             "step_viability.modeling.tuning": {"step_viability.dataset.schema"}}
    outside = {"step_viability.modeling.tuning": {"mlflow", "optuna"}}
    assert module_violations(rows, graph, outside, set()) == [
        "step_viability.modeling.tuning imports mlflow (MLflow)",
        "step_viability.modeling.tuning imports step_viability.dataset.schema (PSV)",
        "step_viability.serving.registry imports step_viability.config (the science)",
        "step_viability.stats imports step_viability.robot (everything else)"]
    assert module_violations(rows, graph, outside, {"step_viability.serving.registry"}) == [
        "step_viability.modeling.tuning imports mlflow (MLflow)",
        "step_viability.modeling.tuning imports step_viability.dataset.schema (PSV)",
        "step_viability.stats imports step_viability.robot (everything else)"]


def test_the_graph_sees_a_known_import() -> None:
    graph = import_graph()
    assert "step_viability.psv.capture_point" in graph["step_viability.dataset.filters"]


HEAVY = ("casadi", "numba", "optuna", "dask", "step_viability.psv.search")
LIGHT_MODULES = ("step_viability.modeling", "step_viability.dataset.schema",
                 "step_viability.workspace", "step_viability.paths",
                 "step_viability.command_line", "step_viability.modeling.design",
                 "step_viability.modeling.params", "step_viability.features.params",
                 "step_viability.serving.params", "step_viability.compute.params",
                 "step_viability.psv.params", "step_viability.config")
def loaded(module: str, heavy: tuple[str, ...]) -> list[str]:
    """Which of ``heavy`` a fresh interpreter has loaded after importing ``module``."""
    code = (f"import sys, {module}\n"
            f"print(','.join(m for m in {heavy!r} if m in sys.modules))")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            check=True)
    return [name for name in result.stdout.strip().split(",") if name]


@pytest.mark.parametrize("module", LIGHT_MODULES)
def test_light_modules_load_without_the_solver(module: str) -> None:
    assert loaded(module, HEAVY) == []


def test_the_solver_check_would_see_casadi() -> None:
    assert loaded("step_viability.psv.capture_point", HEAVY) == ["casadi"]
    assert loaded("step_viability.features.registry", HEAVY) == ["numba"]


def test_the_served_model_carries_every_module_it_imports() -> None:
    """The pyfunc is logged with the files of ``SERVED_SOURCES`` only (models-from-code): every
    module that loading it imports must be among them, or ``mlflow models serve`` fails."""
    from step_viability.serving.artifact import served_files

    graph = import_graph(top_level=True)
    needed, todo = set(), ["step_viability.serving.pyfunc_model"]
    while todo:
        module = todo.pop()
        if module not in needed:
            needed.add(module)
            todo.extend(graph[module])
    served = {module_name(path) for path in served_files()}
    assert sorted(needed - served) == []
