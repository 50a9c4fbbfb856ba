"""What README.md promises a new user holds (issue 24: seven of its sentences were false).

Its length (at most 250 lines), its links into the site, the system packages the tests need (as
.ci/run and tests/helpers install or call them), the extras it names (as pyproject.toml defines them) and
the install hints qtsd prints (they must work from a clone: qtsd is not on PyPI)."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
README = (ROOT / "README.md").read_text()


def _slug(heading: str) -> str:
    """The anchor MkDocs' toc extension (and GitHub) give a heading: lower case, punctuation dropped, - for spaces."""
    text = re.sub(r"[^\w\s-]", "", heading.strip().lower())
    return re.sub(r"[\s]+", "-", text)


def test_the_readme_is_at_most_250_lines():
    assert len(README.splitlines()) <= 250


def test_every_link_of_the_readme_leads_to_a_page_and_heading_that_exist():
    links = re.findall(r"\]\(([^)\s]+)\)", README)
    assert len(links) >= 15
    for link in links:
        if link.startswith(("http://", "https://")):
            continue
        path, _, anchor = link.partition("#")
        target = ROOT / path
        assert target.is_file(), f"README links to {path}, which does not exist"
        if anchor:
            headings = [ln.lstrip("#") for ln in target.read_text().splitlines() if re.match(r"#{1,6} ", ln)]
            assert anchor in {_slug(h) for h in headings}, f"README links to {link}: {path} has no such heading"


def test_the_readme_names_every_system_package_the_tests_need():
    ci = (ROOT / ".ci" / "run").read_text()
    installed = set()
    for line in ci.splitlines():
        if "apt-get install" in line:
            installed |= set(re.search(r"--no-install-recommends ([\w\s.-]+?);", line).group(1).split())
    assert {"chromium", "chromium-driver", "systemd", "libreoffice-calc-nogui"} <= installed
    assert '["gcc"' in (ROOT / "tests" / "helpers" / "shared.py").read_text()  # the C doubles are built with gcc
    apt_line = next(ln for ln in README.splitlines() if "apt-get install" in ln)
    assert installed | {"gcc"} <= set(apt_line.split()), apt_line
    guide = (ROOT / "docs" / "getting-started.md").read_text()
    assert all(package in guide for package in installed | {"gcc"})


def test_the_extras_the_readme_names_exist_and_no_hint_names_the_package_index():
    extras = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    named = set(re.findall(r"'\.\[(\w+)\]'", README))
    assert {"plot", "campaign", "bench", "docs", "test"} <= named
    assert named <= set(extras), named - set(extras)
    hints = []
    for source in (ROOT / "qtsd").rglob("*.py"):
        hints += re.findall(r"pip install '([^']+)'", source.read_text())
    assert len(hints) >= 3
    for hint in hints:
        assert re.fullmatch(r"\.\[(\w+)\]", hint) and hint[2:-1] in extras, f"qtsd prints pip install '{hint}'"


def test_the_readme_s_two_commands_are_the_ones_ci_runs():
    commands = [ln.strip() for ln in README.splitlines() if ln.startswith("    python3 -m venv .venv")]
    assert len(commands) == 2
    install_and_run, test = commands
    assert install_and_run.endswith(".venv/bin/qtsd sim --log dry-run.mcap")
    assert test.endswith(".venv/bin/python -m pytest -q")
    ci = (ROOT / ".ci" / "run").read_text()
    assert '.venv/bin/python -m pytest -q -m "not slow"' in ci and ".venv/bin/python -m pytest -q -m slow" in ci


def test_qtsd_check_passes_the_input_model_and_refuses_n_d_unequal_p(tmp_path):
    """The configuration page: `qtsd check` refuses n_d != p, and the input model (n_d = 2) passes
    (issue 24: README.md said it refused n_d != 4)."""
    from helpers.fuzz_toml import run_cli

    good = tmp_path / "input.toml"
    good.write_text('[observer]\ndisturbance_model = "input"\n')
    status, out, err, escaped = run_cli(["check", str(good)])
    assert escaped is None and status == 0, err
    assert "n_d = p" in out
    bad = tmp_path / "three.toml"
    bad.write_text("[observer]\ndisturbance_matrix = [[1, 0, 0], [0, 1, 0], [0, 0, 1], [0, 0, 0]]\n")
    status, out, err, escaped = run_cli(["check", str(bad)])
    assert escaped is None and status == 2 and "n_d = p" in err and len(err.strip().splitlines()) == 1, err
