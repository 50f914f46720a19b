"""The size rules of docs/architecture.md "Conventions": no module over 600 lines, no function over
80 lines (a compiled numba kernel excepted: its loops stay in one body so that it compiles to one
loop nest), counted on every Python file of the project."""

from __future__ import annotations

import ast
import os
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
MAX_FILE_LINES = 600
MAX_FUNCTION_LINES = 80
SKIP = {"runs", "lbdsil.egg-info", "build", "__pycache__"}


def _python_files() -> list[Path]:
    found = []
    for top, dirs, files in os.walk(ROOT):
        dirs[:] = [d for d in dirs if d not in SKIP and not d.startswith(".")]  # no venv, caches, git
        found += [Path(top) / f for f in files if f.endswith(".py")]
    return sorted(found)


def _is_kernel(fn: ast.FunctionDef | ast.AsyncFunctionDef) -> bool:
    return any("njit" in ast.unparse(d) for d in fn.decorator_list)


def test_no_module_is_over_600_lines():
    files = _python_files()
    assert len(files) > 100  # the walk found the project
    long = {str(p.relative_to(ROOT)): n for p in files if (n := len(p.read_text().splitlines())) > MAX_FILE_LINES}
    assert long == {}, f"modules over {MAX_FILE_LINES} lines: split them along a seam"


def test_no_function_is_over_80_lines_but_compiled_kernels():
    long, kernels = {}, 0
    for p in _python_files():
        for node in ast.walk(ast.parse(p.read_text(), str(p))):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                n = node.end_lineno - node.lineno + 1
                if _is_kernel(node):
                    kernels += 1
                elif n > MAX_FUNCTION_LINES:
                    long[f"{p.relative_to(ROOT)}:{node.lineno} {node.name}"] = n
    assert kernels > 10  # the kernels were recognised as such
    assert long == {}, f"functions over {MAX_FUNCTION_LINES} lines"
