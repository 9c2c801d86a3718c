"""How the package is laid out: imports at module top, so a module's dependencies are read
in one place, except where loading late is the point."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parent.parent / "jaxcompact"
#: The CLI loads JAX only once the input is checked; meshio and Dask are optional extras.
LATE = {"cli.py": None, "export.py": {"meshio"}, "sweep.py": {"dask", "distributed"}}


def _late_imports(path: Path) -> list[tuple[int, str]]:
    found = []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
            for inner in ast.walk(node):
                if isinstance(inner, ast.Import):
                    found += [(inner.lineno, a.name) for a in inner.names]
                elif isinstance(inner, ast.ImportFrom):
                    found.append((inner.lineno, "." * inner.level + (inner.module or "")))
    return found


def test_imports_are_at_module_top_except_the_deliberately_late_ones():
    stray = []
    for path in sorted(PACKAGE.glob("*.py")):
        allowed = LATE.get(path.name, set())
        if allowed is None:
            continue
        stray += [f"{path.name}:{line} {name}" for line, name in _late_imports(path)
                  if name.split(".")[0] not in allowed]
    assert stray == []


def test_the_late_import_finder_sees_a_function_level_import(tmp_path):
    module = tmp_path / "m.py"
    module.write_text("import os\n\ndef f():\n    from .x import y\n    import json\n")
    assert _late_imports(module) == [(4, ".x"), (5, "json")]


def _package_imports(path: Path) -> set[str]:
    """The package's modules that ``path`` imports (at any level)."""
    found = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.ImportFrom) and node.level == 1:
            if node.module:
                found.add(node.module.split(".")[0])
            else:
                found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith("jaxcompact."):
            found.add(node.module.split(".")[1])
        elif isinstance(node, ast.Import):
            found.update(a.name.split(".")[1] for a in node.names
                         if a.name.startswith("jaxcompact."))
    modules = {p.stem for p in PACKAGE.glob("*.py")}
    return found & modules - {path.stem}


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Every import cycle, each once, as the path that closes it."""
    cycles, seen = [], set()

    def walk(node, path):
        for nxt in sorted(graph.get(node, ())):
            if nxt in path:
                cycle = path[path.index(nxt):]
                key = frozenset(cycle)
                if key not in seen:
                    seen.add(key)
                    cycles.append(cycle + [nxt])
            else:
                walk(nxt, path + [nxt])

    for start in sorted(graph):
        walk(start, [start])
    return cycles


def test_the_package_has_no_import_cycle():
    graph = {path.stem: _package_imports(path) for path in PACKAGE.glob("*.py")}
    assert _cycles(graph) == []
    # The host loop and the single run: simulation -> batch -> system, never back.
    assert "batch" in graph["simulation"] and "system" in graph["batch"]
    assert "simulation" not in graph["batch"] and not {"batch", "simulation"} & graph["system"]


def test_the_cycle_finder_sees_a_cycle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c", "a"]]


@pytest.mark.parametrize("first", ["simulation", "batch", "system"])
def test_the_engine_modules_import_in_any_order(first):
    code = f"import jaxcompact.{first}, jaxcompact.simulation as s, jaxcompact.batch as b\n" \
           "assert b.system.System is s.System and issubclass(s.Compaction, s.System)\n"
    # A fresh interpreter imports JAX: allow for a busy machine.
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=600)
    assert proc.returncode == 0, proc.stderr
