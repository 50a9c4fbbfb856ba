"""The developer guide's map points at files and names that exist (a map that lies sends a change astray),
and no page of the documentation names a path or module that is not there (issue 24: four stale test paths).

The map and the change table are on docs/developer/index.md (they were README.md's, before the docs site)."""

from __future__ import annotations

import ast
import importlib
import io
import re
import tokenize
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
GUIDE = ROOT / "docs" / "developer" / "index.md"
PAGES = sorted((ROOT / "docs").rglob("*.md")) + [ROOT / "README.md"]


def _section(heading: str) -> str:
    text = GUIDE.read_text()
    assert f"\n{heading}\n" in text, f"{GUIDE.relative_to(ROOT)} has no section {heading!r}"
    return text.split(f"\n{heading}\n", 1)[1].split("\n## ", 1)[0]


def _code_map() -> dict[str, str]:
    """The "How it is built" block: each path it names (folder lines, then their indented modules) -> its line."""
    block = [ln[4:] for ln in _section("## How it is built").splitlines() if ln.startswith("    ")]
    assert len(block) > 50, "the map's indented block is missing"
    entries, folder = {}, ""
    for line in block:
        name = line.split()[0] if line.strip() else ""
        if not name or not re.fullmatch(r"[\w./-]+", name):
            continue
        if not line.startswith(" "):  # a top-level line: a folder (qtsd/plant/) or a file (qtsd/config.py)
            folder = name if name.endswith("/") else ""
            entries[name] = line
        elif folder and line.startswith("    ") and not line.startswith("     "):
            entries[folder + name] = line
    return entries


def test_every_path_the_developer_map_names_exists():
    paths = re.findall(r"`((?:qtsd|drivers|tests|config)/[^`]*)`", _section("## Where a change goes"))
    assert len(paths) >= 15
    for path in paths:
        assert (ROOT / path).exists(), path
    entries = _code_map()
    assert len(entries) >= 60
    for path in entries:
        assert (ROOT / path).exists(), f"the code map names {path}, which does not exist"


def _map_blocks() -> dict[str, str]:
    """Each top-level line of the map (qtsd/plant/, qtsd/config.py, drivers/adam.py) with its indented lines."""
    blocks, top = {}, None
    for line in _section("## How it is built").splitlines():
        if not line.startswith("    ") or not line.strip():
            continue
        if not line.startswith("     "):
            top = line.split()[0]
            blocks[top] = line
        elif top:
            blocks[top] += "\n" + line
    return blocks


def test_the_code_map_lists_every_module_of_the_tree():
    """A new module gets its line in the map (GUIDE.md): every module of qtsd/ and drivers/ is named in the
    block of its folder (qtsd/tools/ holds bench/'s modules on its bench/ lines), or has its own line."""
    blocks = _map_blocks()
    modules = [p for p in list((ROOT / "qtsd").rglob("*.py")) + list((ROOT / "drivers").glob("*.py"))
               if not p.name.startswith("_")]
    assert len(modules) > 60
    for module in modules:
        rel = module.relative_to(ROOT).as_posix()
        if rel in blocks:
            continue
        owners = [top for top in blocks if top.endswith("/") and rel.startswith(top)]
        assert owners, f"{rel}: no folder of the developer guide's code map holds it"
        block = blocks[max(owners, key=len)]
        assert re.search(rf"(?<![\w.]){re.escape(module.name)}\b", block), \
            f"{rel} is not on the developer guide's code map"


def test_the_names_the_developer_map_gives_are_defined_where_it_says():
    import drivers
    import qtsd.cli.main
    from qtsd.control.controller import StepResult

    assert drivers.REGISTRY and qtsd.cli.main._OUTPUTS and StepResult.record
    assert "\n## Adding a driver\n" in (ROOT / "docs" / "drivers" / "index.md").read_text()


PACKAGES = ["plant", "control", "safety", "runtime", "service", "recording", "sim", "tools", "tools/bench", "campaign",
            "identify", "cli", "live"]


def test_every_package_docstring_lists_every_module_of_its_folder():
    """A reader opens a folder's __init__.py and finds each module named, with a line on what it is."""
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


# A repository path in a page: qtsd/..., tests/..., drivers/..., config/..., systemd/..., docs/... not inside
# another path (/etc/qtsd/qtsd.toml, /opt/qtsd/venv, the channel /qtsd/cycle) and not a placeholder (DIR/...).
PATH = re.compile(r"(?<![\w/.<>$-])((?:qtsd|tests|drivers|config|systemd|docs)/[\w./*-]*[\w/*])")
# A module path: qtsd.recording.reader.read_run, drivers.make_driver (not the metadata records qtsd.file,
# qtsd.repair, nor the schema titles qtsd.Cycle, ...: those are names in the log, on the log page).
MODULE = re.compile(r"(?<![\w/.-])((?:qtsd|drivers)(?:\.\w+)+)")
LOG_NAMES = {"qtsd.file", "qtsd.repair", "qtsd.Cycle", "qtsd.SimPlant", "qtsd.Event",
             "drivers.name"}  # the placeholder of "Adding a driver"
# Paths in another project's tree that a page cites as the source of a fact (Advantech's DAQNavi Linux
# driver source, on the service page): not paths of this repository.
ELSEWHERE = {"drivers/driver_base/src/lnx_ko/main.c", "drivers/inc/linux/biosysfshelper.h"}


def _named(pattern) -> list[tuple[str, str]]:
    found = []
    for page in PAGES:
        text = page.read_text()
        text = re.sub(r"\]\([^)]*\)", "]", text)  # a Markdown link's target is checked by mkdocs --strict
        for match in pattern.finditer(text):
            found.append((page.relative_to(ROOT).as_posix(), match.group(1).rstrip(".")))
    return found


def test_no_page_names_a_path_that_does_not_exist():
    named = _named(PATH)
    assert len(named) > 100
    missing = sorted({f"{page}: {path}" for page, path in named if path not in ELSEWHERE
                      and not (list(ROOT.glob(path)) if "*" in path else (ROOT / path).exists())})
    assert not missing, "pages name paths that do not exist:\n" + "\n".join(missing)


def _resolves(dotted: str) -> bool:
    parts = dotted.split(".")
    for cut in range(len(parts), 0, -1):
        try:
            thing = importlib.import_module(".".join(parts[:cut]))
        except ImportError:
            continue
        try:
            for attr in parts[cut:]:
                thing = getattr(thing, attr)
        except AttributeError:
            return False
        return True
    return False


def test_no_page_names_a_module_or_name_that_does_not_exist():
    named = [(page, name) for page, name in _named(MODULE) if name not in LOG_NAMES]
    assert len(named) > 10
    missing = sorted({f"{page}: {name}" for page, name in named if not _resolves(name)})
    assert not missing, "pages name modules or names that do not exist:\n" + "\n".join(missing)


@pytest.mark.parametrize("stale", ["tests/test_driver_contract.py", "tests/safety_rules.py"])
def test_the_path_check_finds_a_stale_path(stale, tmp_path):
    """The check above can fail: a path that is not in the tree is reported."""
    assert not (ROOT / stale).exists()
    assert PATH.findall(f"see `{stale}`, not /etc/qtsd/qtsd.toml or /qtsd/cycle") == [stale]


# The code's (and the shipped configurations') own comments and docstrings point at paths and sections too (issue 23: "No stale path anywhere"):
# a comment that sends a reader to a test file's old place at the top of tests/, or to a section README.md no
# longer has (its sections moved into the site), is a map that lies.
TREES = ["qtsd", "drivers", "systemd", "tests", "config"]
# A page and the section the comment names on it: (docs/safety.md, "When the DAQ is lost").
PAGE_SECTION = re.compile(r"(docs/[\w/-]+\.md),?\s+\(?\"([^\"]+)\"")
# README.md named with a section, as the units do (README.md, then the heading in quotes).
README_SECTION = re.compile(r"README(?:\.md|'s)?,?\s+\(?\"([^\"]+)\"")
# Lines that name README.md as the file itself, or as history (what it held before the docs site).
README_AS_FILE = re.compile(r"README\.md\b|before the docs site|/README|README = ")


def _comment_lines(path: Path) -> list[tuple[int, str]]:
    """The lines of a file's comments and docstrings: for Python by its tokens and syntax tree (a string in
    code, like a test's deliberately stale example, is not a comment); for TOML what follows a #; for a unit or a
    C file every line."""
    text = path.read_text(errors="replace")
    if path.suffix == ".toml":
        return [(n, line.split("#", 1)[1]) for n, line in enumerate(text.splitlines(), 1) if "#" in line]
    if path.suffix != ".py":
        return list(enumerate(text.splitlines(), 1))
    lines = []
    for token in tokenize.generate_tokens(io.StringIO(text).readline):
        if token.type == tokenize.COMMENT:
            lines.append((token.start[0], token.string))
    for node in ast.walk(ast.parse(text)):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and node.body:
            first = node.body[0]
            if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant) \
                    and isinstance(first.value.value, str):
                lines += [(first.lineno + i, ln) for i, ln in enumerate(first.value.value.splitlines())]
    return lines


def _code_files() -> list[Path]:
    files = []
    for tree in TREES:
        files += [p for p in (ROOT / tree).rglob("*") if p.is_file() and "__pycache__" not in p.parts
                  and p.suffix in {".py", ".c", ".h", ".service", ".rules", ".socket", ".conf", ".toml"}]
    return sorted(files)


def _headings(page: Path) -> set[str]:
    """A page's headings and the bold lead-ins of its paragraphs (**The blind-time budget.**)."""
    text = page.read_text()
    found = {ln.lstrip("#").strip() for ln in text.splitlines() if re.match(r"#{1,6} ", ln)}
    found |= {m.rstrip(".") for m in re.findall(r"^\*\*([^*]+)\*\*", text, flags=re.M)}
    return found


def _stale_in_comments(lines, where: str) -> list[str]:
    readme_headings = _headings(ROOT / "README.md")
    stale = []
    for number, line in lines:
        at = f"{where}:{number}"
        for match in PATH.finditer(line):
            path = match.group(1).rstrip(".")
            if path in ELSEWHERE or "github:" in line:  # a path in another project's tree, cited as a source
                continue
            if not (list(ROOT.glob(path)) if "*" in path else (ROOT / path).exists()):
                stale.append(f"{at}: names {path}, which does not exist")
        for page, section in PAGE_SECTION.findall(line):
            if (ROOT / page).is_file() and not any(section.startswith(h) or h.startswith(section)
                                                   for h in _headings(ROOT / page)):
                stale.append(f"{at}: names section {section!r} of {page}, which has none")
        named = README_SECTION.findall(line)
        for section in named:
            if section not in readme_headings:
                stale.append(f"{at}: names README section {section!r}, which does not exist")
        if "README" in line and not named and not README_AS_FILE.search(line):
            stale.append(f"{at}: names the README, whose sections moved to docs/: name the page")
    return stale


def test_no_comment_or_docstring_names_a_path_or_section_that_does_not_exist():
    files = _code_files()
    assert len(files) > 200
    stale = []
    for path in files:
        stale += _stale_in_comments(_comment_lines(path), path.relative_to(ROOT).as_posix())
    assert not stale, "comments and docstrings point at what is not there:\n" + "\n".join(stale)


@pytest.mark.parametrize("comment, finding", [
    ("# see tests/test_driver_contract.py", "names tests/test_driver_contract.py"),
    ("# (README \"Sensor health\")", "names README section 'Sensor health'"),
    ("# the README's scenario table", "names the README"),
    ("# (docs/safety.md, \"Sensor health\")", "names section 'Sensor health' of docs/safety.md"),
])
def test_the_comment_check_finds_a_stale_reference(comment, finding):
    """The check above can fail: each kind of stale reference is reported, and a live one is not."""
    assert [finding in s for s in _stale_in_comments([(1, comment)], "x.py")] == [True]
    assert _stale_in_comments([(1, "# docs/safety.md, \"When the DAQ is lost\"; README.md, \"Sources\"")],
                              "x.py") == []
