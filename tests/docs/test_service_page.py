"""What docs/service.md states of the unit that depends on the machine: the exposure figure of
`systemd-analyze security`, which the page gives with the systemd version and date it was measured on."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
PAGE = re.sub(r"\s+", " ", (ROOT / "docs" / "service.md").read_text())


@pytest.mark.slow
def test_the_exposure_the_page_gives_is_what_that_systemd_version_says():
    """"`systemd-analyze security --offline=yes` of systemd 252 rates it 0.6, "SAFE", on the 2-core sandbox on
    2026-12-21": with systemd 252 the unit rates exactly that; another version may weigh differently (then the
    unit test's bound, at most 1.0, is what holds)."""
    said = re.search(r"`systemd-analyze security --offline=yes` of systemd (\d+) rates it ([\d.]+), \"(\w+)\", "
                     r"on the [\w -]+ on (\d{4}-\d\d-\d\d)", PAGE)
    assert said, "the figure lost its version or its date"
    tool = shutil.which("systemd-analyze")
    if tool is None:
        pytest.skip("systemd-analyze is not installed here (Debian package systemd; .ci/run installs it)")
    version = subprocess.run([tool, "--version"], capture_output=True, text=True, timeout=30).stdout.split()[1]
    if version != said.group(1):
        pytest.skip(f"systemd {version} here, the page's figure is systemd {said.group(1)}'s")
    out = subprocess.run([tool, "security", "--offline=yes", str(ROOT / "systemd" / "qtsd.service")],
                         capture_output=True, text=True, timeout=60).stdout
    level = re.search(r"Overall exposure level for qtsd\.service: ([\d.]+) (\w+)", out)
    assert level and (level.group(1), level.group(2)) == (said.group(2), said.group(3)), out[-500:]
