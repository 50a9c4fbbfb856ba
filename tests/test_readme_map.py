"""The README's developer map points at files and names that exist (a map that lies sends a change astray)."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
HEADING = "## For developers: where a change goes"


def _map() -> str:
    text = (ROOT / "README.md").read_text()
    return text.split(HEADING + "\n", 1)[1].split("\n## ", 1)[0]


def test_every_path_the_developer_map_names_exists():
    paths = re.findall(r"`((?:qtsd|drivers|tests|config)/[^`]*)`", _map())
    assert len(paths) >= 15
    for path in paths:
        assert (ROOT / path).exists(), path


def test_the_names_the_developer_map_gives_are_defined_where_it_says():
    import drivers
    import qtsd.cli
    from qtsd.control.controller import StepResult

    assert drivers.REGISTRY and qtsd.cli._OUTPUTS and StepResult.record
    assert "Adding a driver" in (ROOT / "README.md").read_text()
