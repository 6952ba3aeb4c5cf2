"""The package's layering, read from its imports (docs/architecture.md): which package may
import which, that the light packages load without the solver, and that no import cycle
exists between modules."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

import step_viability

PACKAGE = Path(step_viability.__file__).parent


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def imported_modules(path: Path, modules: set[str], top_level: bool = False) -> set[str]:
    """The ``modules`` that ``path`` imports: at any depth (a function-level import runs
    when the function does) or, with ``top_level``, the imports that run when the module is
    imported (module level, outside ``if TYPE_CHECKING``), which is what a cycle needs.
    ``from package import submodule`` imports the submodule, not the package's names."""
    name = module_name(path)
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


def test_the_graph_sees_a_known_import() -> None:
    graph = import_graph()
    assert "step_viability.psv.capture_point" in graph["step_viability.dataset.filters"]


@pytest.mark.parametrize("module", ["step_viability.modeling", "step_viability.dataset.schema",
                                    "step_viability.workspace", "step_viability.modeling.design"])
def test_light_modules_load_without_the_solver(module: str) -> None:
    code = (f"import sys, {module}\n"
            "heavy = ('casadi', 'step_viability.psv.search')\n"
            "print(','.join(m for m in heavy if m in sys.modules))")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            check=True)
    assert result.stdout.strip() == "", f"{module} loads {result.stdout.strip()}"


def test_the_solver_check_would_see_casadi() -> None:
    code = ("import sys, step_viability.psv.capture_point\n"
            "print('casadi' in sys.modules)")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                            check=True)
    assert result.stdout.strip() == "True"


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
