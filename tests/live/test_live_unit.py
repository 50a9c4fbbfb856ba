"""systemd/qtsd-live.service as systemd reads it (systemd-analyze offline, as tests/service/test_systemd_unit.py
checks the daemon's unit), and as it must sit beside qtsd.service: it reads the daemon's log directory and
nothing else, on loopback only, while the daemon keeps no network at all."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
UNIT = ROOT / "systemd" / "qtsd-live.service"
DAEMON_UNIT = ROOT / "systemd" / "qtsd.service"
PAGE = ROOT / "docs" / "live.md"  # the live view's page (the README's section before the docs site)


def _keys(path: Path) -> dict[str, list[str]]:
    keys: dict[str, list[str]] = {}
    for line in path.read_text().splitlines():
        line = line.strip()
        if line and not line.startswith(("#", ";", "[")):
            key, _, value = line.partition("=")
            keys.setdefault(key.strip(), []).append(value.strip())
    return keys


def _analyze():
    tool = shutil.which("systemd-analyze")
    if tool is None:
        pytest.skip("systemd-analyze is not installed here (Debian package systemd; .ci/run installs it)")
    return tool


@pytest.mark.slow
def test_systemd_rates_the_live_unit_at_most_2_and_finds_nothing_to_say(tmp_path):
    out = subprocess.run([_analyze(), "security", "--offline=yes", str(UNIT)], capture_output=True, text=True,
                         timeout=60)
    exposure = [ln for ln in out.stdout.splitlines() if "Overall exposure level" in ln]
    assert exposure, out.stdout + out.stderr
    assert float(exposure[0].split(":")[1].split()[0]) <= 2.0, exposure[0]
    unit = tmp_path / "qtsd-live.service"  # verify checks that the program exists; it is not in /opt here
    unit.write_text(re.sub(r"(?m)^ExecStart=\S+", "ExecStart=/bin/true", UNIT.read_text()))
    out = subprocess.run([_analyze(), "verify", "--man=no", str(unit)], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stdout.strip() == "" and out.stderr.strip() == "", out.stdout + out.stderr


def test_the_live_unit_reads_the_daemons_logs_on_loopback_and_the_daemon_keeps_no_network():
    live, daemon = _keys(UNIT), _keys(DAEMON_UNIT)
    assert daemon["PrivateNetwork"] == ["yes"] and daemon["RestrictAddressFamilies"] == ["AF_UNIX"]
    logs = f"/var/log/{daemon['LogsDirectory'][0]}"
    exec_start = live["ExecStart"][0].split()
    assert exec_start[1:3] == ["live", "--log-dir"] and exec_start[3] == logs
    assert live["ReadOnlyPaths"] == [logs] and "LogsDirectory" not in live  # it never creates or chowns them
    # the logs are the daemon's group's (0750, and files 0640 by its UMask): membership is what it needs
    assert live["SupplementaryGroups"] == daemon["Group"] and int(daemon["LogsDirectoryMode"][0], 8) & 0o050
    assert live["User"] != daemon["User"] and live["User"][0] not in daemon["SupplementaryGroups"][0].split()
    assert live["PrivateDevices"] == ["yes"]  # group qtsd owns the DAQ nodes: none of them here
    assert live["IPAddressAllow"] == ["localhost"] and live["IPAddressDeny"] == ["any"]
    for option in ("--http", "--listen"):
        host = exec_start[exec_start.index(option) + 1].rsplit(":", 1)[0]
        assert host == "127.0.0.1"
    assert "--allow-control" not in exec_start  # read-only unless an operator's drop-in says otherwise


def test_every_live_unit_line_the_readme_quotes_is_in_the_unit():
    section = PAGE.read_text()
    quoted = re.findall(r"`([A-Z][A-Za-z]+)=([^`]+)`", section)
    assert len(quoted) >= 4
    unit = _keys(UNIT)
    for key, value in quoted:
        assert value in unit.get(key, []), f"docs/live.md quotes {key}={value}; the unit has {key}={unit.get(key)}"
