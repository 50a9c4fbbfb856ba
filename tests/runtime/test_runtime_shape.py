"""The runtime's shape, as issue 23 asks it: short functions, a docstring on everything public, and a cycle
of three phases the runner calls in order (read, update, write), the middle one without I/O or a clock.

Read from the source with ast, so that a new function that breaks a rule fails here by name.
"""

import ast
from pathlib import Path

import qtsd.runtime

RUNTIME = Path(qtsd.runtime.__file__).parent
FUNCTION_MAX_LINES = 60  # issue 23: no function outside the argument parser exceeds 60 lines
PHASE_MAX_LINES = 40  # issue 23: ControlCycle's phases are each at most 40 lines
PHASES = ("read", "update", "write")


def _modules():
    for path in sorted(RUNTIME.glob("*.py")):
        yield path, ast.parse(path.read_text(), filename=str(path))


def _functions(tree):
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            yield node


def _lines(node) -> int:
    return node.end_lineno - node.lineno + 1


def _cycle_class():
    tree = ast.parse((RUNTIME / "cycle.py").read_text())
    return next(n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == "ControlCycle")


def test_no_function_of_the_runtime_is_longer_than_60_lines():
    long = [f"{path.name}:{f.lineno} {f.name} ({_lines(f)} lines)"
            for path, tree in _modules() for f in _functions(tree) if _lines(f) > FUNCTION_MAX_LINES]
    assert not long, long


def test_every_public_class_function_and_method_of_the_runtime_has_a_docstring():
    missing = []
    for path, tree in _modules():
        for node in tree.body:
            if isinstance(node, (ast.ClassDef, ast.FunctionDef)) and not node.name.startswith("_"):
                if ast.get_docstring(node) is None:
                    missing.append(f"{path.name}:{node.lineno} {node.name}")
                if isinstance(node, ast.ClassDef):
                    missing += [f"{path.name}:{m.lineno} {node.name}.{m.name}" for m in node.body
                                if isinstance(m, ast.FunctionDef) and not m.name.startswith("_")
                                and ast.get_docstring(m) is None]
    assert not missing, missing


def test_the_cycle_has_three_phases_of_at_most_40_lines():
    methods = {m.name: m for m in _cycle_class().body if isinstance(m, ast.FunctionDef)}
    assert set(PHASES) <= set(methods)
    assert {p: _lines(methods[p]) for p in PHASES if _lines(methods[p]) > PHASE_MAX_LINES} == {}


def test_the_update_phase_reads_no_clock_and_calls_no_driver():
    update = next(m for m in _cycle_class().body if isinstance(m, ast.FunctionDef) and m.name == "update")
    names = {n.id for n in ast.walk(update) if isinstance(n, ast.Name)}
    attributes = {n.attr for n in ast.walk(update) if isinstance(n, ast.Attribute)}
    assert not names & {"time", "stall_clock", "timing"}, names
    assert not attributes & {"driver", "perf_counter", "monotonic", "recorder"}, attributes


def test_the_runner_calls_the_three_phases_in_order():
    tree = ast.parse((RUNTIME / "runner.py").read_text())
    one_cycle = next(f for f in _functions(tree) if f.name == "one_cycle")
    on_cycle = sorted((n.lineno, n.func.attr) for n in ast.walk(one_cycle) if isinstance(n, ast.Call)
                      and isinstance(n.func, ast.Attribute) and isinstance(n.func.value, ast.Name)
                      and n.func.value.id == "cycle")
    assert [name for _, name in on_cycle] == list(PHASES)


def test_the_record_is_made_in_the_write_phase_only():
    # issue 23: the runner used to add its timing fields to the cycle's record afterwards; it now hands
    # them to the write phase, and nothing in the runtime stores into a record after it is made.
    stores = []
    for path, tree in _modules():
        for node in ast.walk(tree):
            if isinstance(node, ast.Subscript) and isinstance(node.ctx, ast.Store) \
                    and isinstance(node.value, ast.Name) and node.value.id == "record":
                stores.append(f"{path.name}:{node.lineno}")
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "update" \
                    and isinstance(node.func.value, ast.Name) and node.func.value.id == "record":
                stores.append(f"{path.name}:{node.lineno}")
    assert not stores, stores
