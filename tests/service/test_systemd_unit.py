"""systemd/qtsd.service: as systemd reads it, and as the service page (docs/service.md) describes it.

systemd-analyze (Debian's `systemd` package; .ci/run installs it) works
offline, without systemd as PID 1: `security --offline=yes` rates the sandbox
and lists the device ACL it derives from DevicePolicy=/DeviceAllow=;
`verify` reports unknown keys and bad values. DeviceAllow=char-NAME names a
device group of /proc/devices (systemd.resource-control(5)); Advantech's
DAQNavi driver base registers its nodes as "daq" (alloc_chrdev_region and
class_create(THIS_MODULE, "daq") in drivers/driver_base/src/lnx_ko/main.c of
DAQNavi's Linux driver source, e.g. ultype/sirius-simulation
models/device_driver_3rd_party/.../linux_driver_source_3.2.11.0_64bit).
"""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

from qtsd.config import Config

ROOT = Path(__file__).resolve().parents[2]
UNIT = ROOT / "systemd" / "qtsd.service"
README = ROOT / "README.md"
PAGE = ROOT / "docs" / "service.md"  # the README's section "Running the plant as a service" before the docs site
SERVICE_HEADING = "## Running the plant as a service"


def _unit() -> dict[str, list[str]]:
    """[Service] and [Unit] keys of the unit file, each with its values in order."""
    keys: dict[str, list[str]] = {}
    for line in UNIT.read_text().splitlines():
        line = line.strip()
        if not line or line.startswith(("#", ";", "[")):
            continue
        key, _, value = line.partition("=")
        keys.setdefault(key.strip(), []).append(value.strip())
    return keys


def _service_section() -> str:
    return PAGE.read_text()


def _analyze():
    tool = shutil.which("systemd-analyze")
    if tool is None:
        pytest.skip("systemd-analyze is not installed here (Debian package systemd; .ci/run installs it)")
    return tool


@pytest.mark.slow
def test_systemd_rates_the_sandbox_at_most_1_and_allows_the_daqnavi_nodes():
    out = subprocess.run([_analyze(), "security", "--offline=yes", str(UNIT)], capture_output=True, text=True,
                         timeout=60)
    exposure = [ln for ln in out.stdout.splitlines() if "Overall exposure level" in ln]
    assert exposure, out.stdout + out.stderr
    assert float(exposure[0].split(":")[1].split()[0]) <= 1.0, exposure[0]
    acl = [ln for ln in out.stdout.splitlines() if ln.lstrip("✓✗ ").startswith("DeviceAllow=")]
    assert acl, out.stdout
    allowed = set(re.findall(r"char-[\w-]+:\w+", acl[0]))
    assert {"char-daq:rw", "char-comedi:rw", "char-ttyUSB:rw", "char-ttyS:rw"} <= allowed, acl[0]
    assert not any(a.startswith("char-usb_device") for a in allowed)  # not the node DAQNavi uses


@pytest.mark.slow
def test_systemd_verify_finds_nothing_to_say_about_the_unit(tmp_path):
    # verify also checks that ExecStart's program exists; on this machine it is not installed in /opt.
    unit = tmp_path / "qtsd.service"
    unit.write_text(re.sub(r"(?m)^ExecStart=\S+", "ExecStart=/bin/true", UNIT.read_text()))
    out = subprocess.run([_analyze(), "verify", "--man=no", str(unit)], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stdout.strip() == "" and out.stderr.strip() == "", out.stdout + out.stderr


def test_every_unit_line_the_readme_quotes_is_in_the_unit():
    unit, section = _unit(), _service_section()
    quoted = re.findall(r"`([A-Z][A-Za-z]+)=([^`]+)`", section)
    assert len(quoted) >= 12
    for key, value in quoted:
        assert value in unit.get(key, []), f"docs/service.md quotes {key}={value}; the unit has {key}={unit.get(key)}"


def test_readme_and_unit_agree_on_the_user_groups_and_paths():
    unit, section = _unit(), _service_section()
    user, group = unit["User"][0], unit["Group"][0]
    useradd = next(ln for ln in section.splitlines() if "useradd" in ln)
    assert useradd.split("#")[0].split()[-1] == user and "--user-group" in useradd and group == user
    for extra in unit["SupplementaryGroups"][0].split():
        assert f"`{extra}`" in section
        if extra != "dialout":  # Debian's own group of the serial ports; qtsd-operators is the recipe's
            assert re.search(rf"groupadd --system {extra}\b", section), extra
    socket_group = re.search(r'service\.socket_group = "([^"]+)"', section).group(1)
    assert socket_group in unit["SupplementaryGroups"][0].split()  # the daemon may chgrp only to its own groups
    assert int(unit["RuntimeDirectoryMode"][0], 8) & 0o001  # operators outside group qtsd reach the socket
    program, config_file = unit["ExecStart"][0].split()[0], unit["ExecStart"][0].split()[2]
    assert f"{Path(program).parents[1]}/bin/pip install" in section and f" {config_file}" in section
    assert f"/var/log/{unit['LogsDirectory'][0]}/" in section
    assert f"--home-dir /var/lib/{unit['StateDirectory'][0]}" in useradd
    socket = unit["Environment"][0].split("=", 1)[1]
    assert socket == f"/run/{unit['RuntimeDirectory'][0]}/control.sock" == Config().service.socket_path
    assert f"`{socket}`" in section
    documentation = unit["Documentation"][0].removeprefix("file://")
    assert f"README.md {documentation}" in section


def test_readme_and_unit_agree_on_the_device_nodes():
    unit, section = _unit(), _service_section()
    assert unit["DevicePolicy"] == ["closed"]
    in_unit = {v.split()[0] for v in unit["DeviceAllow"]}
    in_readme = set(re.findall(r"`DeviceAllow=(char-\w+) rw`", section))
    assert in_unit == in_readme == {"char-daq", "char-comedi", "char-ttyUSB", "char-ttyS"}
    rules = [ln.strip() for ln in section.splitlines() if "==" in ln and not ln.strip().startswith("#")]
    for kernel in ('KERNEL=="daq[0-9]*"', 'KERNEL=="comedi[0-9]*"'):  # the nodes the unit's Group= must own
        rule = next(r for r in rules if kernel in r)
        assert f'GROUP="{unit["Group"][0]}"' in rule and 'MODE="0660"' in rule
    assert any('SUBSYSTEM=="daq"' in r for r in rules)  # the device class biokernbase creates


def test_every_readme_section_the_unit_names_exists_and_leads_to_its_page():
    # The units' comments name README.md sections; README.md keeps each as a short section that links to
    # the page holding what the comment promises (accounts, paths, udev rules; the live unit's install).
    text = README.read_text()
    headings = {ln.lstrip("#").strip() for ln in text.splitlines() if ln.startswith("#")}
    pages = {"Running the plant as a service": "docs/service.md", "The live view (qtsd live)": "docs/live.md"}
    for unit in (UNIT, ROOT / "systemd" / "qtsd-live.service"):
        named = re.findall(r'README(?:\.md)?,\s*"([^"]+)"', unit.read_text())
        assert named, unit.name
        for name in named:
            assert name in headings, f"{unit.name} points to README section {name!r}, which does not exist"
            section = text.split(f"## {name}\n", 1)[1].split("\n## ", 1)[0]
            assert f"]({pages[name]})" in section, f"README section {name!r} does not link to {pages[name]}"


def test_restarts_leave_the_adam_4024_watchdog_time_to_act():
    # A start-up addresses the ADAM-4024, and every frame it receives restarts its host watchdog
    # (ADAM 4000 manual, 4024 command review): restarts closer together than the watchdog period
    # would keep the pumps at their last output while start-ups keep failing (docs/drivers/adam.md).
    from drivers.adam import AdamDriverSection

    (restart_sec,) = _unit()["RestartSec"]
    assert restart_sec.endswith("s")
    assert float(restart_sec[:-1]) > AdamDriverSection.model_fields["host_watchdog_s"].default + 1.0
    adam_page = (ROOT / "docs" / "drivers" / "adam.md").read_text()
    assert f"`RestartSec` ({float(restart_sec[:-1]):g} s)" in adam_page  # the adam driver's page says the same
