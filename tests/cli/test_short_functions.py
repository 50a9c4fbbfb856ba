"""Issue 23 in the top rooms: no function longer than 60 lines but the argument parser, and a docstring on
every public class, in the rooms that use the runner (cli, sim, tools, live, campaign, service, identify,
recording). tools/bench/controller.py is left out until its benchmarks are split (another brief)."""

from __future__ import annotations

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
ROOMS = ["cli", "sim", "tools", "live", "campaign", "service", "identify", "recording"]
MAX_LINES = 60
EXEMPT = {("qtsd/cli/main.py", "build_parser"), ("qtsd/tools/bench/controller.py", None)}


def _files():
    for room in ROOMS:
        for path in sorted((ROOT / "qtsd" / room).rglob("*.py")):
            name = str(path.relative_to(ROOT))
            if (name, None) not in EXEMPT:
                yield name, ast.parse(path.read_text())


def test_no_function_of_the_top_rooms_is_longer_than_60_lines():
    long = [f"{name}:{node.lineno} {node.name} ({node.end_lineno - node.lineno + 1} lines)"
            for name, tree in _files() for node in ast.walk(tree)
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef))
            and node.end_lineno - node.lineno + 1 > MAX_LINES and (name, node.name) not in EXEMPT]
    assert not long, long


def test_every_public_class_of_the_top_rooms_says_what_it_is():
    bare = [f"{name}:{node.lineno} {node.name}" for name, tree in _files() for node in ast.walk(tree)
            if isinstance(node, ast.ClassDef) and not node.name.startswith("_") and not ast.get_docstring(node)]
    assert not bare, bare
