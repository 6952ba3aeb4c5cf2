"""Every module a stage imports is among the stage's deps in dvc.yaml, so that an edit to it
reruns the stage: the stage script's import closure, read from the import graph of
tests/test_structure.py, with the package data of its packages (pyproject.toml), against the
files and directories the stage lists."""

from __future__ import annotations

import ast
import copy
import re
import tomllib
from pathlib import Path

import pytest
import yaml

from test_structure import PACKAGE, import_graph, imported_modules

ROOT = PACKAGE.parents[1]
SCRIPT = re.compile(r"\bpython\s+(stages/\S+\.py)\b")


def stages_of(dvc: dict) -> dict[str, dict]:
    """Stage name → its definition; a ``foreach`` stage is one entry (``name@*``), since its
    branches share their code deps."""
    return {(f"{name}@*" if "foreach" in stage else name): stage.get("do", stage)
            for name, stage in dvc["stages"].items()}


def module_path(module: str) -> str:
    """The repository path of a ``step_viability`` module (a package is its ``__init__``)."""
    relative = Path("src", *module.split("."))
    if (ROOT / relative).is_dir():
        return str(relative / "__init__.py")
    return str(relative.with_suffix(".py"))


def has_code(module: str) -> bool:
    """Whether the module holds a statement besides its docstring: one that holds none
    (an empty package ``__init__``) cannot change what a stage writes."""
    return file_has_code(module_path(module))


def file_has_code(path: str) -> bool:
    """:func:`has_code` of the Python file at the repository path ``path``."""
    body = ast.parse((ROOT / path).read_text()).body
    return any(not (i == 0 and isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant))
               for i, node in enumerate(body))


def closure(script: str, graph: dict[str, set[str]]) -> set[str]:
    """The ``step_viability`` modules that running ``script`` may import, at any depth, with
    the packages whose ``__init__`` each import runs."""
    start = imported_modules(ROOT / script, set(graph), name=Path(script).stem)
    found: set[str] = set()
    todo = list(start)
    while todo:
        module = todo.pop()
        if module in found:
            continue
        found.add(module)
        todo.extend(graph[module])
        parts = module.split(".")
        todo.extend(".".join(parts[:i]) for i in range(1, len(parts)))
    return found


def package_data(modules: set[str]) -> set[str]:
    """The files that ``[tool.setuptools.package-data]`` declares for the packages of
    ``modules`` (read at run time, like the C export's ``runtime/*.c``)."""
    declared = tomllib.loads((ROOT / "pyproject.toml").read_text())
    globs = declared.get("tool", {}).get("setuptools", {}).get("package-data", {})
    packages = {m.rpartition(".")[0] for m in modules} | modules
    return {str(path.relative_to(ROOT))
            for package, patterns in globs.items() if package in packages
            for pattern in patterns
            for path in (ROOT / "src" / Path(*package.split("."))).glob(pattern)}


def covered(path: str, deps: list[str]) -> bool:
    """Whether ``path`` is a dep or lies under a directory dep."""
    return any(path == dep or path.startswith(dep.rstrip("/") + "/") for dep in deps)


def needed_files(name: str, stage: dict, graph: dict[str, set[str]]) -> set[str]:
    """The stage's script, the modules of its import closure that hold code, and their
    package data."""
    script = SCRIPT.search(stage["cmd"])
    assert script, f"{name}: no `python stages/<name>.py` in {stage['cmd']!r}"
    modules = closure(script.group(1), graph)
    return ({script.group(1)} | {module_path(m) for m in modules if has_code(m)}
            | package_data(modules))


def missing_deps(dvc: dict, graph: dict[str, set[str]]) -> dict[str, list[str]]:
    """Stage → the files of its import closure (and its script) that its deps miss."""
    missing = {}
    for name, stage in stages_of(dvc).items():
        needed = needed_files(name, stage, graph)
        if absent := sorted(p for p in needed if not covered(p, stage.get("deps", []))):
            missing[name] = absent
    return missing


def broad_deps(dvc: dict, graph: dict[str, set[str]]) -> dict[str, list[str]]:
    """Stage → its code deps that reach past its closure: a file it cannot import, or a
    directory holding a module with code that it cannot import (an edit there would rerun
    the stage for nothing). A package's command line (``__main__.py``) counts as part of
    the package (the label fingerprint hashes every file of ``psv/``)."""
    broad = {}
    for name, stage in stages_of(dvc).items():
        needed = needed_files(name, stage, graph)
        found = []
        for dep in stage.get("deps", []):
            if not dep.startswith(("src/", "stages/")):
                continue
            if (ROOT / dep).is_dir():
                files = [str(p.relative_to(ROOT)) for p in (ROOT / dep).rglob("*.py")
                         if p.name != "__main__.py"]
                reaches_past = any(f not in needed and file_has_code(f) for f in files)
            else:
                reaches_past = dep not in needed
            if reaches_past:
                found.append(dep)
        if found:
            broad[name] = found
    return broad


@pytest.fixture(scope="module")
def dvc() -> dict:
    return yaml.safe_load((ROOT / "dvc.yaml").read_text())


@pytest.fixture(scope="module")
def graph() -> dict[str, set[str]]:
    return import_graph()


def test_every_stage_lists_the_modules_it_imports(dvc: dict, graph: dict) -> None:
    assert missing_deps(dvc, graph) == {}


def test_no_stage_lists_code_it_cannot_import(dvc: dict, graph: dict) -> None:
    assert broad_deps(dvc, graph) == {}


def test_the_check_sees_a_dep_broader_than_the_closure(dvc: dict, graph: dict) -> None:
    edited = copy.deepcopy(dvc)
    edited["stages"]["balance"]["deps"].append("src/step_viability/serving/registry.py")
    edited["stages"]["conditions"]["deps"].append("src/step_viability/compute")
    assert broad_deps(edited, graph) == {
        "balance": ["src/step_viability/serving/registry.py"],
        "conditions": ["src/step_viability/compute"]}


def test_every_code_dep_exists(dvc: dict) -> None:
    """A dep on a renamed or removed file would be silently satisfied by nothing."""
    absent = sorted({dep for stage in stages_of(dvc).values() for dep in stage.get("deps", [])
                     if dep.startswith(("src/", "stages/")) and not (ROOT / dep).exists()})
    assert absent == []


def test_the_check_sees_a_removed_dep(dvc: dict, graph: dict) -> None:
    edited = copy.deepcopy(dvc)
    edited["stages"]["balance"]["deps"].remove("src/step_viability/config.py")
    edited["stages"]["train"]["do"]["deps"].remove("src/step_viability/modeling/design.py")
    edited["stages"]["export"]["deps"].remove("src/step_viability/serving/c_export")
    missing = missing_deps(edited, graph)
    assert set(missing) == {"balance", "train@*", "export"}
    assert missing["balance"] == ["src/step_viability/config.py"]
    assert missing["train@*"] == ["src/step_viability/modeling/design.py"]
    assert {"src/step_viability/serving/c_export/emitters.py",
            "src/step_viability/serving/c_export/runtime/find.c"} <= set(missing["export"])
    assert all(p.startswith("src/step_viability/serving/c_export/") for p in missing["export"])


def test_package_data_counts_as_code() -> None:
    files = package_data({"step_viability.serving.c_export.helpers"})
    assert "src/step_viability/serving/c_export/runtime/find.c" in files
    assert package_data({"step_viability.serving.forest"}) == set()


def test_a_directory_dep_covers_its_files_only() -> None:
    assert covered("src/step_viability/psv/solve.py", ["src/step_viability/psv"])
    assert covered("src/step_viability/psv/solve.py", ["src/step_viability/psv/"])
    assert not covered("src/step_viability/psv_extra.py", ["src/step_viability/psv"])
    assert not covered("src/step_viability/psv/solve.py", ["src/step_viability/psv/params.py"])


def test_the_closure_follows_imports_and_packages(graph: dict) -> None:
    found = closure("stages/train.py", graph)
    assert {"step_viability.modeling.design", "step_viability.dataset.schema",
            "step_viability", "step_viability.modeling"} <= found
    assert "step_viability.psv.solve" not in found
    assert not has_code("step_viability.modeling") and has_code("step_viability")
