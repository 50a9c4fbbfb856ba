"""Issue 23's numbers for the safety layer in parts: no class in qtsd/safety longer than 200 lines or with
more than 15 attributes (distinct ``self.x =`` names), no function longer than 60 lines.

Counted from the source's syntax tree (ast), as a reader would count them: a class's lines from its
``class`` line to its last, a function's from its ``def`` (decorators excluded) to its last line."""

from __future__ import annotations

import ast
from pathlib import Path

SAFETY = Path(__file__).resolve().parents[2] / "qtsd" / "safety"
MAX_CLASS_LINES, MAX_ATTRIBUTES, MAX_FUNCTION_LINES = 200, 15, 60


def _trees():
    files = sorted(SAFETY.glob("*.py"))
    assert len(files) >= 10, files  # the parts are there to be counted
    return [(f.name, ast.parse(f.read_text())) for f in files]


def _attributes(cls: ast.ClassDef) -> set[str]:
    """Every name assigned as ``self.x = ...`` (also in tuples and augmented assignments) in the class."""
    names = set()
    for node in ast.walk(cls):
        targets = []
        if isinstance(node, ast.Assign):
            targets = node.targets
        elif isinstance(node, (ast.AugAssign, ast.AnnAssign)):
            targets = [node.target]
        for t in targets:
            for el in ast.walk(t):
                if isinstance(el, ast.Attribute) and isinstance(el.value, ast.Name) and el.value.id == "self":
                    names.add(el.attr)
    return names


def test_no_safety_class_is_longer_than_200_lines_or_holds_more_than_15_attributes():
    too_big = []
    for name, tree in _trees():
        for node in ast.walk(tree):
            if isinstance(node, ast.ClassDef):
                lines = node.end_lineno - node.lineno + 1
                attrs = _attributes(node)
                if lines > MAX_CLASS_LINES or len(attrs) > MAX_ATTRIBUTES:
                    too_big.append(f"{name}: {node.name} {lines} lines, {len(attrs)} attributes {sorted(attrs)}")
    assert not too_big, too_big


def test_no_safety_function_is_longer_than_60_lines():
    too_long = [f"{name}: {node.name} {node.end_lineno - node.lineno + 1} lines"
                for name, tree in _trees() for node in ast.walk(tree)
                if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef))
                and node.end_lineno - node.lineno + 1 > MAX_FUNCTION_LINES]
    assert not too_long, too_long


def test_the_counter_sees_a_class_that_breaks_the_rule():
    """The rule's counter counts: a class with 16 attributes is reported."""
    source = "class Big:\n    def __init__(self):\n" + "".join(f"        self.a{k} = {k}\n" for k in range(16))
    cls = ast.parse(source).body[0]
    assert len(_attributes(cls)) == 16


def test_every_public_class_and_function_of_qtsd_safety_has_a_docstring():
    """Issue 23: docstrings on every public class and function of the pure packages (public: no leading
    underscore, at module level or a method of a public class; properties and dunder methods other
    than __init__'s class are counted as their class's)."""
    missing = []
    for name, tree in _trees():
        for node in tree.body:
            if isinstance(node, (ast.FunctionDef, ast.ClassDef)) and not node.name.startswith("_"):
                if ast.get_docstring(node) is None:
                    missing.append(f"{name}: {node.name}")
                if isinstance(node, ast.ClassDef):
                    missing += [f"{name}: {node.name}.{f.name}" for f in node.body
                                if isinstance(f, ast.FunctionDef) and not f.name.startswith("_")
                                and ast.get_docstring(f) is None
                                and not any(isinstance(d, ast.Attribute) and d.attr == "setter" for d in f.decorator_list)]
    assert not missing, missing
