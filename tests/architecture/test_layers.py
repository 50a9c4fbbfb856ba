"""The layers import downward (docs/developer/layers.md, ARCHITECTURE.md "Layers import downward").

Read from the source with ast, not by importing: every import statement of qtsd/ and drivers/ counts,
inside functions and under TYPE_CHECKING too (tests/architecture/import_graph.py says how each is
resolved). A failure names the importing file and line, the module imported and the two rooms.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

import import_graph as graph

ROOT = Path(__file__).resolve().parents[2]


def _problems(root: Path) -> list[str]:
    imports = graph.all_imports(root)
    return (graph.breaches(imports) + graph.cycle_report("room", graph.room_graph(imports), imports)
            + graph.cycle_report("file", graph.file_graph(imports), imports))


def test_no_import_runs_upward_and_no_cycle_between_rooms_or_files():
    imports = graph.all_imports(ROOT)
    assert len(imports) > 300, "the walk found too few imports: did it read qtsd/ and drivers/?"
    rooms = {graph.room_of(m) for i in imports for m in (i.importer, i.imported)}
    assert {"plant", "drivers", "config", "control", "safety", "runtime", "recording", "cli"} <= rooms
    problems = _problems(ROOT)
    assert not problems, "\n".join(problems)


def test_every_room_of_the_tree_has_its_layer():
    """A new folder of qtsd/ must be placed in the order before it can import or be imported."""
    placed = {room for level in graph.LAYERS for room in level}
    found = {graph.room_of(m) for m in graph.find_modules(ROOT)}
    assert found - placed == set(), "rooms in no layer (add them to LAYERS and docs/developer/layers.md)"
    assert placed - found == set(), "layers name rooms that no longer exist"


def test_the_declared_edges_join_rooms_of_one_layer_one_way_and_each_is_used():
    for low, high in graph.EDGES:
        assert graph.level_of(low) == graph.level_of(high), (low, high)
        assert (high, low) not in graph.EDGES, (low, high)
    rooms = graph.room_graph(graph.all_imports(ROOT))
    assert {(low, high) for low, high in graph.EDGES if high not in rooms.get(low, ())} == set(), \
        "edges nothing imports along: take them out of EDGES and docs/developer/layers.md"


def test_the_developers_page_names_the_same_order_and_edges():
    """docs/developer/layers.md shows the order as one line per layer and the edges as `a -> b`: the same
    as LAYERS and EDGES, so the page and the test cannot drift apart."""
    page = (ROOT / "docs" / "developer" / "layers.md").read_text()
    block = page.split("<!-- layers -->\n", 1)[1].split("<!-- /layers -->", 1)[0]
    shown = [tuple(r.strip() for r in line.split(":", 1)[1].split(","))
             for line in block.splitlines() if re.match(r"\s*\d+:", line)]
    assert shown == [tuple(level) for level in graph.LAYERS]
    edges = page.split("<!-- edges -->\n", 1)[1].split("<!-- /edges -->", 1)[0]
    assert set(re.findall(r"`([\w/]+) -> ([\w/]+)`", edges)) == set(graph.EDGES)


def _write(root: Path, files: dict[str, str]) -> None:
    for name, text in files.items():
        path = root / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(text)


def test_a_tree_with_an_upward_import_and_a_file_cycle_fails_with_file_line_module_and_rooms(tmp_path):
    """The check itself, on a small tree: so it cannot pass by reading nothing."""
    _write(tmp_path, {
        "qtsd/__init__.py": "",
        "qtsd/plant/__init__.py": "",
        # upward, hidden in a function, relative: plant (layer 1) imports runtime (layer 5)
        "qtsd/plant/physics.py": "import math\n\n\ndef rates():\n    from ..runtime import cycle\n    return cycle\n",
        "qtsd/runtime/__init__.py": "",
        "qtsd/runtime/cycle.py": "from qtsd.runtime.runner import Runner\n",
        # the file cycle, one import under TYPE_CHECKING; and runtime imports plant, so the rooms circle too
        "qtsd/runtime/runner.py": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n"
                                  "    from . import cycle\nimport qtsd.plant\nclass Runner: pass\n",
        "drivers/__init__.py": "from .base import Driver\n",
        "drivers/base.py": "class Driver: pass\n",
    })
    problems = _problems(tmp_path)
    assert ("qtsd/plant/physics.py:5 imports qtsd.runtime.cycle: room 'plant' (layer 1) imports the higher "
            "room 'runtime' (layer 5)") in problems
    cycle = [p for p in problems if p.startswith("a cycle between 2 files")]
    assert cycle == ["a cycle between 2 files (qtsd.runtime.cycle, qtsd.runtime.runner): "
                     "qtsd/runtime/cycle.py:1 imports qtsd.runtime.runner; "
                     "qtsd/runtime/runner.py:3 imports qtsd.runtime.cycle"]
    assert ("a cycle between 2 rooms (plant, runtime): qtsd/plant/physics.py:5 imports qtsd.runtime.cycle; "
            "qtsd/runtime/runner.py:4 imports qtsd.plant") in problems
    assert len(problems) == 3


def test_a_synthetic_tree_that_obeys_the_order_passes(tmp_path):
    _write(tmp_path, {
        "qtsd/__init__.py": "",
        "qtsd/errors.py": "class QtsdError(Exception): pass\n",
        "qtsd/plant/__init__.py": "",
        "qtsd/plant/physics.py": "from qtsd.errors import QtsdError\n",
        "qtsd/cli/__init__.py": "",
        "qtsd/cli/main.py": "def main():\n    from qtsd.plant import physics\n    from .. import errors\n",
        "drivers/__init__.py": "from qtsd.plant.physics import QtsdError\n",
    })
    assert _problems(tmp_path) == []


@pytest.mark.parametrize("low, high, ok", [("tools", "sim", True), ("sim", "tools", False), ("control", "safety", False),
                                           ("sim", "service", False), ("cli", "runtime", True)])
def test_rooms_of_one_layer_import_each_other_only_along_a_declared_edge(low, high, ok):
    imported = {"sim": "qtsd.sim.dry_run", "tools": "qtsd.tools.check", "safety": "qtsd.safety.layer",
                "service": "qtsd.service.daemon", "runtime": "qtsd.runtime.cycle"}[high]
    one = graph.Import(f"qtsd/{low}/x.py", 7, f"qtsd.{low}.x", imported)
    assert (graph.breaches([one]) == []) is ok
