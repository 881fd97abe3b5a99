"""The pure layers (mechanism, protocol, control) do no file I/O: what the import contract cannot see.

pyproject's import-linter contracts keep threads, clocks, os, pathlib and the I/O libraries out of these
packages; a built-in ``open`` or a path's ``read_text`` needs no import, so this test reads their source. The one
exception is the protocol's definition, the DBC, read once at construction (``Codec.from_file``).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2] / "src" / "tvc"
PURE = ("mechanism", "protocol", "control")
FILE_CALLS = {"open", "read_text", "write_text", "read_bytes", "write_bytes", "mkdir", "unlink", "rename", "load_file"}
ALLOWED = {("protocol/codec.py", "from_file", "load_file")}

pytestmark = pytest.mark.parallel


def file_calls(path: Path) -> list[tuple[str, str, int]]:
    """(enclosing function, called name, line) of every call of a file operation in ``path``."""
    found: list[tuple[str, str, int]] = []

    def visit(node: ast.AST, function: str) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)):
                visit(child, child.name)
                continue
            if isinstance(child, ast.Call):
                f = child.func
                name = f.id if isinstance(f, ast.Name) else f.attr if isinstance(f, ast.Attribute) else ""
                if name in FILE_CALLS:
                    found.append((function, name, child.lineno))
            visit(child, function)

    visit(ast.parse(path.read_text()), "<module>")
    return found


def test_the_pure_layers_make_no_file_calls_but_the_dbc_read():
    seen_allowed = set()
    modules = [p for layer in PURE for p in sorted((ROOT / layer).rglob("*.py"))]
    assert len(modules) >= 25
    for path in modules:
        rel = path.relative_to(ROOT).as_posix()
        for function, name, line in file_calls(path):
            assert (rel, function, name) in ALLOWED, f"{rel}:{line}: {name}() in {function} (the pure layers do no file I/O)"
            seen_allowed.add((rel, function, name))
    assert seen_allowed == ALLOWED  # the exception still exists as written (else drop it from ALLOWED)


def test_the_check_finds_a_file_call(tmp_path):
    sample = tmp_path / "m.py"
    lines = ["def save(p):", "    with open(p, 'w') as f:", "        f.write('x')", "    p.with_suffix('.b').write_text('y')"]
    sample.write_text("\n".join(lines) + "\n")
    assert file_calls(sample) == [("save", "open", 2), ("save", "write_text", 4)]
