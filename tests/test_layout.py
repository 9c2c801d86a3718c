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


@pytest.mark.parametrize("first", ["simulation", "batch"])
def test_the_engine_modules_import_in_either_order(first):
    # simulation and batch import each other (a single run is a batch of one).
    code = f"import jaxcompact.{first}, jaxcompact.simulation as s, jaxcompact.batch as b\n" \
           "assert s.batch is b and b.simulation is s and b.Batch and s.Compaction\n"
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
