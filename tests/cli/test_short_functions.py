"""Issue 23 everywhere: no function longer than 60 lines but the argument parser, and a docstring on every
public class, in every module of qtsd/ and drivers/ (the pure rooms' own tests check their methods too:
tests/safety/test_parts_small.py, tests/runtime/test_runtime_shape.py)."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
MAX_LINES = 60
EXEMPT = {("qtsd/cli/main.py", "build_parser")}  # one add_argument after another: long, and flat


def _files():
    for top in ("qtsd", "drivers"):
        for path in sorted((ROOT / top).rglob("*.py")):
            yield str(path.relative_to(ROOT)), ast.parse(path.read_text())


def test_no_function_is_longer_than_60_lines_but_the_argument_parser():
    long = [f"{name}:{node.lineno} {node.name} ({node.end_lineno - node.lineno + 1} lines)"
            for name, tree in _files() for node in ast.walk(tree)
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef))
            and node.end_lineno - node.lineno + 1 > MAX_LINES and (name, node.name) not in EXEMPT]
    assert not long, long


def test_every_public_class_says_what_it_is():
    bare = [f"{name}:{node.lineno} {node.name}" for name, tree in _files() for node in ast.walk(tree)
            if isinstance(node, ast.ClassDef) and not node.name.startswith("_") and not ast.get_docstring(node)]
    assert not bare, bare


PURE_AND_RUNNER = ["qtsd/plant", "qtsd/control", "qtsd/safety", "qtsd/runtime", "qtsd/errors.py", "qtsd/section.py",
                   "qtsd/mode.py", "qtsd/record.py"]


def test_every_public_function_and_method_of_the_pure_packages_and_the_runner_says_what_it_does():
    """Issue 23: docstrings on every public class and function of the pure packages and the runner."""
    bare = []
    for top in PURE_AND_RUNNER:
        paths = [ROOT / top] if top.endswith(".py") else sorted((ROOT / top).rglob("*.py"))
        for path in paths:
            tree = ast.parse(path.read_text())
            for node in tree.body:
                members = node.body if isinstance(node, ast.ClassDef) and not node.name.startswith("_") else []
                for item in [node, *members]:
                    if isinstance(item, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)) \
                            and not item.name.startswith("_") and not ast.get_docstring(item):
                        bare.append(f"{path.relative_to(ROOT)}:{item.lineno} {item.name}")
    assert not bare, bare
