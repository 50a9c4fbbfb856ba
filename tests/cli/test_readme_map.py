"""The README's developer map points at files and names that exist (a map that lies sends a change astray)."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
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
    import qtsd.cli.main
    from qtsd.control.controller import StepResult

    assert drivers.REGISTRY and qtsd.cli.main._OUTPUTS and StepResult.record
    assert "Adding a driver" in (ROOT / "README.md").read_text()


PACKAGES = ["plant", "control", "safety", "runtime", "service", "recording", "sim", "tools", "tools/bench", "campaign",
            "identify", "cli", "live"]


def test_every_package_docstring_lists_every_module_of_its_folder():
    """A reader opens a folder's __init__.py and finds each module named, with a line on what it is."""
    import ast

    for package in PACKAGES:
        folder = ROOT / "qtsd" / package
        doc = ast.get_docstring(ast.parse((folder / "__init__.py").read_text())) or ""
        modules = [f.name for f in folder.glob("*.py") if not f.name.startswith("__")]
        modules += [f"{d.name}/" for d in folder.iterdir() if (d / "__init__.py").is_file()]
        assert modules, package
        for module in modules:
            assert module in doc, f"qtsd/{package}/__init__.py does not list {module}"


def test_tests_mirror_the_package_folders():
    """Every package folder of qtsd/ (and drivers/) has its test folder, and no test file sits loose at the top."""
    for package in [p for p in PACKAGES if "/" not in p] + ["drivers"]:
        assert list((ROOT / "tests" / package).glob("test_*.py")), f"tests/{package}/ has no tests"
    assert not list((ROOT / "tests").glob("test_*.py"))
