"""The import graph of qtsd/ and drivers/, read from the source (ast), and the layer rule it must obey.

The rule is written for people in docs/developer/layers.md; LAYERS and EDGES below are the same order
for the test (tests/architecture/test_layers.py checks that the page names it identically).

Every ``import`` and ``from ... import`` statement counts wherever it stands: at the top, inside a
function, under ``if TYPE_CHECKING:``. Relative imports are resolved against the importing file's
package. ``from pkg import name`` is an import of the module pkg.name when that file exists, else of
pkg itself. An import of a.b.c is an edge to a.b.c only (not to a and a.b, whose __init__ files Python
also runs): the __init__ files hold docstrings and re-exports, and counting them would make every
package's re-export a cycle with its own modules. Imports by a computed name (importlib.import_module
with a variable: the driver registry, identify's PEP 562 loader) are not seen; both stay in their room.

Run it as a script to print the room graph, the rule's breaches and the cycles between files:

    .venv/bin/python tests/architecture/import_graph.py [ROOT]
"""

from __future__ import annotations

import ast
import sys
from dataclasses import dataclass
from pathlib import Path

# The rooms, lowest level first. Rooms on one level may import each other only along EDGES.
LAYERS: tuple[tuple[str, ...], ...] = (
    ("qtsd", "errors", "section", "mode", "record"),
    ("plant",),
    ("drivers",),
    ("config", "scenario"),
    ("control", "safety"),
    ("runtime",),
    ("recording",),
    ("sim", "service", "tools", "identify", "campaign", "live"),
    ("tools/bench",),
    ("cli",),
)

# Declared one-way edges between rooms of one level (importer, imported), each in use. Each has its reason
# in docs/developer/layers.md; an edge in both directions would be a cycle, which the test refuses anyway.
EDGES: frozenset[tuple[str, str]] = frozenset({
    ("record", "mode"),
    ("scenario", "config"),
    ("tools", "sim"),
    ("campaign", "sim"),
    ("campaign", "tools"),
    ("live", "service"),
})

PACKAGES = ("qtsd", "drivers")  # the top-level packages whose files the rule covers


@dataclass(frozen=True)
class Import:
    """One import statement's edge: the importing file and line, the module it names."""
    path: str       # the importing file, relative to the root (qtsd/config.py)
    line: int
    importer: str   # its module (qtsd.config)
    imported: str   # the module imported (qtsd.tools.check)


def module_name(relative: Path) -> str:
    """qtsd/tools/check.py -> qtsd.tools.check; qtsd/tools/__init__.py -> qtsd.tools."""
    parts = list(relative.with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def find_modules(root: Path) -> dict[str, Path]:
    """Every module of the covered packages under root: its dotted name -> its path relative to root."""
    modules: dict[str, Path] = {}
    _PACKAGES.clear()  # the rooms are those of the tree read last
    for package in PACKAGES:
        for path in sorted((root / package).rglob("*.py")):
            relative = path.relative_to(root)
            if "__pycache__" not in relative.parts:
                modules[module_name(relative)] = relative
                if relative.name == "__init__.py":
                    _PACKAGES.add(module_name(relative))
    return modules


def _resolve(module: str, is_package: bool, level: int, name: str | None) -> str:
    """The absolute module of a relative import (level dots, then name) made from ``module``."""
    if level == 0:
        return name or ""
    base = module.split(".") if is_package else module.split(".")[:-1]
    if level > 1:
        base = base[: len(base) - (level - 1)]
    return ".".join(base + ([name] if name else []))


def imports_of(root: Path, relative: Path, modules: dict[str, Path]) -> list[Import]:
    """Every import in one file that names a covered module, in the order they appear."""
    source = (root / relative).read_text(encoding="utf-8")
    tree = ast.parse(source, filename=str(relative))
    importer = module_name(relative)
    is_package = relative.name == "__init__.py"
    found: list[Import] = []

    def add(node: ast.stmt, target: str) -> None:
        if target.split(".")[0] in PACKAGES:
            found.append(Import(relative.as_posix(), node.lineno, importer, target))

    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                add(node, alias.name)
        elif isinstance(node, ast.ImportFrom):
            base = _resolve(importer, is_package, node.level, node.module)
            for alias in node.names:
                submodule = f"{base}.{alias.name}"
                add(node, submodule if submodule in modules else base)
    return sorted(set(found), key=lambda i: (i.line, i.imported))


def room_of(module: str) -> str:
    """The room a module lives in: its folder below qtsd/ (a nested package such as qtsd/tools/bench is a
    room of its own, "tools/bench"), a top-level module of qtsd its own room (config), the qtsd package's
    __init__ the room "qtsd", and all of drivers/ the room "drivers"."""
    parts = module.split(".")
    if parts[0] == "drivers":
        return "drivers"
    if len(parts) == 1:
        return "qtsd"
    folders = [parts[k] for k in range(1, len(parts)) if ".".join(parts[: k + 1]) in _PACKAGES]
    return "/".join(folders) if folders else parts[1]


_PACKAGES: set[str] = set()  # the packages (folders with __init__.py) of the tree find_modules read last


def level_of(room: str) -> int:
    for level, rooms in enumerate(LAYERS):
        if room in rooms:
            return level
    raise KeyError(room)


def all_imports(root: Path) -> list[Import]:
    modules = find_modules(root)
    return [i for relative in modules.values() for i in imports_of(root, relative, modules)]


def breaches(imports: list[Import]) -> list[str]:
    """Each import that runs against the order: one line naming the file, line, module and both rooms."""
    lines = []
    for i in imports:
        low, high = room_of(i.importer), room_of(i.imported)
        if low == high:
            continue
        for room in (low, high):
            try:
                level_of(room)
            except KeyError:
                lines.append(f"{i.path}:{i.line} imports {i.imported}: room {room!r} is in no layer "
                             "(tests/architecture/import_graph.py LAYERS)")
                break
        else:
            if level_of(high) > level_of(low):
                lines.append(f"{i.path}:{i.line} imports {i.imported}: room {low!r} (layer {level_of(low)}) "
                             f"imports the higher room {high!r} (layer {level_of(high)})")
            elif level_of(high) == level_of(low) and (low, high) not in EDGES:
                lines.append(f"{i.path}:{i.line} imports {i.imported}: room {low!r} imports {high!r} of "
                             f"its own layer {level_of(low)} without a declared edge (EDGES)")
    return lines


def room_graph(imports: list[Import]) -> dict[str, set[str]]:
    """Room -> the other rooms it imports."""
    graph: dict[str, set[str]] = {}
    for i in imports:
        low, high = room_of(i.importer), room_of(i.imported)
        graph.setdefault(low, set())
        if low != high:
            graph[low].add(high)
    return graph


def file_graph(imports: list[Import]) -> dict[str, set[str]]:
    """Module -> the other modules it imports."""
    graph: dict[str, set[str]] = {}
    for i in imports:
        graph.setdefault(i.importer, set())
        if i.importer != i.imported:
            graph[i.importer].add(i.imported)
    return graph


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected parts of more than one node (Tarjan), each sorted, largest first."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []
    counter = 0
    nodes = sorted(set(graph) | {n for targets in graph.values() for n in targets})

    def visit(start: str) -> None:  # iterative: a deep import chain must not hit the recursion limit
        nonlocal counter
        work = [(start, iter(sorted(graph.get(start, ()))))]
        index[start] = low[start] = counter
        counter += 1
        stack.append(start)
        on_stack.add(start)
        while work:
            node, successors = work[-1]
            for successor in successors:
                if successor not in index:
                    index[successor] = low[successor] = counter
                    counter += 1
                    stack.append(successor)
                    on_stack.add(successor)
                    work.append((successor, iter(sorted(graph.get(successor, ())))))
                    break
                if successor in on_stack:
                    low[node] = min(low[node], index[successor])
            else:
                work.pop()
                if work:
                    low[work[-1][0]] = min(low[work[-1][0]], low[node])
                if low[node] == index[node]:
                    part = []
                    while True:
                        member = stack.pop()
                        on_stack.discard(member)
                        part.append(member)
                        if member == node:
                            break
                    if len(part) > 1:
                        found.append(sorted(part))

    for node in nodes:
        if node not in index:
            visit(node)
    return sorted(found, key=lambda part: (-len(part), part))


def _shortest_cycle(start: str, graph: dict[str, set[str]], members: set[str]) -> list[str]:
    """The nodes of a shortest way from start back to itself inside members (breadth first)."""
    came_from: dict[str, str] = {}
    frontier = [start]
    while frontier:
        following = []
        for node in frontier:
            for successor in sorted(graph.get(node, ())):
                if successor == start:
                    way = [node]
                    while way[-1] != start:
                        way.append(came_from[way[-1]])
                    return way[::-1]
                if successor in members and successor not in came_from:
                    came_from[successor] = node
                    following.append(successor)
        frontier = following
    return [start]


def cycle_report(kind: str, graph: dict[str, set[str]], imports: list[Import]) -> list[str]:
    """One line per cycle: its members, and the imports (file:line) of one shortest way round it."""
    node_of = room_of if kind == "room" else (lambda module: module)
    lines = []
    for part in cycles(graph):
        way = _shortest_cycle(part[0], graph, set(part))
        steps = []
        for a, b in zip(way, way[1:] + way[:1]):
            first = min((i for i in imports if node_of(i.importer) == a and node_of(i.imported) == b),
                        key=lambda i: (i.path, i.line))
            steps.append(f"{first.path}:{first.line} imports {first.imported}")
        lines.append(f"a cycle between {len(part)} {kind}s ({', '.join(part)}): {'; '.join(steps)}")
    return lines


def main(argv: list[str]) -> int:
    root = Path(argv[1]) if len(argv) > 1 else Path(__file__).resolve().parents[2]
    imports = all_imports(root)
    graph = room_graph(imports)
    print("room -> rooms it imports")
    for room in sorted(graph, key=lambda r: (level_of(r) if any(r in layer for layer in LAYERS) else 99, r)):
        print(f"  {room:10} -> {', '.join(sorted(graph[room])) or '-'}")
    problems = breaches(imports)
    print(f"\nimports against the order: {len(problems)}")
    for line in problems:
        print("  " + line)
    room_cycles, file_cycles = cycles(graph), cycles(file_graph(imports))
    print(f"\ncycles between rooms: {len(room_cycles)}")
    for part in room_cycles:
        print(f"  {len(part)} rooms: {', '.join(part)}")
    print(f"\ncycles between files: {len(file_cycles)}")
    for part in file_cycles:
        print(f"  {len(part)} files: {', '.join(part)}")
    return 1 if problems or room_cycles or file_cycles else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
