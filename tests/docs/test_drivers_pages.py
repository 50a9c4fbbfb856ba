"""What the driver pages (docs/drivers/*.md) state as defaults and figures holds in the code.

The pages' tables and sentences are written by hand (unlike the configuration reference, generated from
the code), so each figure here is read off the page and computed from the real driver sections and the
default configuration: a changed default that the page still names fails here."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from qtsd.config import Config

ROOT = Path(__file__).resolve().parents[2]
DRIVERS = ROOT / "docs" / "drivers"


def _page(name: str) -> str:
    return re.sub(r"\s+", " ", (DRIVERS / name).read_text())


def _table(name: str) -> dict[str, list[str]]:
    """A page's key table: each key of the first column (`a`, `b`) -> the cells after it."""
    rows = {}
    for line in (DRIVERS / name).read_text().splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if line.startswith("| `") and len(cells) >= 2:
            for key in re.findall(r"`(\w+)`", cells[0]):
                rows[key] = cells[1:]
    return rows


def test_the_daqnavi_page_s_defaults_are_the_driver_s():
    """docs/drivers/daqnavi.md's table: `device` `USB-4716,BID#0`; `input_channels`, `output_channels` 0-3, 0-1;
    `input_range`, `output_range` `0-5V`; `library` `libbiodaq.so`; `heartbeat_do_channel` none; the value
    ranges `0-5V`, `0-10V`, `+-5V`, `+-10V` (outputs: unipolar only)."""
    from drivers.daqnavi import VALUE_RANGES, DaqNaviDriverSection

    table, section = _table("daqnavi.md"), DaqNaviDriverSection(kind="daqnavi")
    assert table["device"][0] == f"`{section.device}`"
    assert table["input_channels"][0] == (f"{section.input_channels[0]}-{section.input_channels[-1]}, "
                                          f"{section.output_channels[0]}-{section.output_channels[-1]}")
    assert table["input_range"][0] == f"`{section.input_range}`" == f"`{section.output_range}`"
    assert table["library"][0] == f"`{section.library}`"
    assert table["heartbeat_do_channel"][0] == "none" and section.heartbeat_do_channel is None
    named = re.findall(r"`([+\-\w]+V)`", table["input_range"][1])
    assert set(named) == set(VALUE_RANGES) == set(DaqNaviDriverSection.model_fields["input_range"].annotation.__args__)
    outputs = DaqNaviDriverSection.model_fields["output_range"].annotation.__args__
    assert "unipolar only" in table["input_range"][1] and all(not r.startswith("+-") for r in outputs)


def test_the_daqnavi_page_s_count_of_fallback_error_names_is_the_driver_s():
    """docs/drivers/daqnavi.md: "falls back to the 53 codes of DAQNavi 4.0's `bdaqctrl.h`, and any other code
    prints as `unknown error code (0x…)`"; ErrorDeviceNotExist is 0xE0000015, ErrorDeviceIoTimeOut 0xE000001C,
    ErrorDeviceCommunicationFailed 0xE0000023."""
    from drivers.daqnavi import ERROR_NAMES

    page = _page("daqnavi.md")
    count = int(re.search(r"falls back to the (\d+) codes", page).group(1))
    assert count == len(ERROR_NAMES)
    for name, code in re.findall(r"`(Error\w+) \((0x[0-9A-F]+)\)`", page):
        assert ERROR_NAMES[int(code, 16)] == name
    assert len(re.findall(r"`(Error\w+) \((0x[0-9A-F]+)\)`", page)) == 3


def test_the_comedi_page_s_defaults_are_the_driver_s():
    """docs/drivers/comedi.md: "`input_subdevice` / `output_subdevice` (default -1: find them)", "0..`input_max_v`
    (0-5 V on a PCI-1716)", "`device` (`/dev/comedi0`)", "`analog_reference` (`ground`, `common` or `diff`)",
    "`library` (`libcomedi.so.0`)"."""
    from drivers.comedi import ComediDriverSection

    page, section = _page("comedi.md"), ComediDriverSection(kind="comedi")
    assert section.input_subdevice == section.output_subdevice == -1 and "(default -1: find them)" in page
    assert section.input_max_v == 5.0 and "(0-5 V on a PCI-1716)" in page
    assert f"`device` (`{section.device}`)" in page and f"`library` (`{section.library}`)" in page
    references = ComediDriverSection.model_fields["analog_reference"].annotation.__args__
    assert "`analog_reference` (`ground`, `common` or `diff`)" in page and references == ("ground", "common", "diff")


def test_the_wiring_the_driver_index_gives_is_the_default_configuration_s():
    """docs/drivers/index.md: "each across a 220 Ω shunt (`sensors.shunt_resistance_ohm`) into AI0..AI3. 4 mA reads
    0.88 V, 20 mA reads 4.40 V. An open loop reads 0 V, and NE43 marks it failed." and "The pumps do not run below
    `pumps.zero_flow_voltage_v` (0.5 V); qtsd drives a stopped pump at 0 V"; "`oversampling` (1)",
    "`oversampling_filter` (`median` or `mean`)"."""
    from drivers.hardware import HardwareDriverSection
    from qtsd.plant.signals import FAILED, classify_current, shunt_currents_a

    page, config = _page("index.md"), Config()
    shunt = config.sensors.shunt_resistance_ohm
    assert f"a {shunt:.0f} Ω shunt" in page
    assert f"4 mA reads {4e-3 * shunt:.2f} V, 20 mA reads {20e-3 * shunt:.2f} V" in page
    assert [classify_current(i) for i in shunt_currents_a([0.0] * 4, shunt)] == [FAILED] * 4  # an open loop
    assert f"`pumps.zero_flow_voltage_v` ({config.pumps.zero_flow_voltage_v[0]} V)" in page
    assert config.pumps.zero_flow_voltage_v[0] == config.pumps.zero_flow_voltage_v[1]
    fields = HardwareDriverSection.model_fields
    assert f"`oversampling` ({fields['oversampling'].default})" in page
    assert set(fields["oversampling_filter"].annotation.__args__) == {"median", "mean"}
    assert "`oversampling_filter` (`median` or `mean`)" in page


def test_the_adam_page_s_defaults_and_bounds_are_the_driver_s():
    """docs/drivers/adam.md: "`input_address` (1), `output_address` (2), `input_channels` (0-7), `output_channels`
    (0-3)" and "`host_watchdog_s` (10), `safe_output_v` ([0, 0])"; the ADAM-4017+ on "its 4-20 mA range (range
    code 07)"."""
    from drivers.adam import INPUT_RANGE, INPUT_RANGES, AdamDriverSection

    page, section, fields = _page("adam.md"), AdamDriverSection(kind="adam"), AdamDriverSection.model_fields
    assert f"`input_address` ({section.input_address}), `output_address` ({section.output_address})" in page
    for key, said in (("input_channels", "0-7"), ("output_channels", "0-3")):
        item = fields[key].annotation.__args__[0].__metadata__[0].metadata
        bounds = {type(m).__name__: m for m in item}
        assert f"`{key}` ({said})" in page and f"{bounds['Ge'].ge}-{bounds['Le'].le}" == said
    assert f"`host_watchdog_s` ({section.host_watchdog_s:g})" in page
    assert f"`safe_output_v` ([{', '.join(f'{v:g}' for v in section.safe_output_v)}])" in page
    assert f"its {INPUT_RANGES[INPUT_RANGE]} range (range code {INPUT_RANGE})" in page


def test_the_hil_page_s_option_defaults_are_qtsd_plant_s():
    """docs/drivers/hil.md: "`--watchdog-dialect X0X1|XY`: the ADAM-4024's watchdog commands (default `X0X1`:
    `$AAX0nnnn`/`$AAX1`)", "`--input-range CODE`: the ADAM-4017+ range of every channel (default 07)", "`--late-module
    both|4017|4024`", "`--over-range value|marker`"; 07 is the 4-20 mA range code (ADAM 4000 Series User's Manual,
    the 4017+ command set table, p. 4-16)."""
    from drivers.adam import INPUT_RANGES
    from qtsd.cli.main import build_parser

    page = _page("hil.md")
    args = build_parser().parse_args(["plant", "--pty"])
    assert f"(default `{args.watchdog_dialect}`: `$AAX0nnnn`/`$AAX1`)" in page
    assert f"the ADAM-4017+ range of every channel (default {args.input_range})" in page
    assert INPUT_RANGES[args.input_range] == "4-20 mA"
    assert args.late_module == "both"
    for option in ("--watchdog-dialect", "--late-module", "--over-range"):
        (named,) = re.findall(rf"`{option} ([\w|]+)`", page)
        for choice in named.split("|"):  # each choice the page names is taken, and no other
            assert getattr(build_parser().parse_args(["plant", "--pty", option, choice]),
                           option[2:].replace("-", "_")) == choice
        with pytest.raises(SystemExit):
            build_parser().parse_args(["plant", "--pty", option, "none-of-them"])


@pytest.mark.slow
def test_qtsd_plant_logs_the_true_state_once_a_second_of_plant_time(tmp_path):
    """docs/drivers/hil.md: "`--log` records the plant's true state once a second of plant time on `/qtsd/sim/plant`
    (50 states a wall second at `--speed 50`)" and "The first line `qtsd plant` prints is the port's path"."""
    import sys

    from helpers import warm
    from qtsd.recording.reader import read_run

    log = tmp_path / "plant.mcap"
    run = warm.run([sys.executable, "-m", "qtsd.cli", "plant", "--pty", "--speed", "50", "--duration-s", "40",
                    "--log", str(log)], capture_output=True, text=True, timeout=120, cwd=tmp_path,
                   env=warm.default_env())  # forked from the warm interpreter (tests/helpers/warm.py)
    assert run.returncode == 0, run.stderr
    assert run.stdout.splitlines()[0].startswith("/dev/pts/")
    t_s = [p["t_s"] for p in read_run(log).plant]
    assert "levels_m" in read_run(log).plant[0]
    # at most one a plant second (a state late under load is not caught up), and not one an exchange: on a quiet
    # machine the steps were 1.02-1.23 s (38 states, 2026-12-21). The states cover the whole run, with no gap a
    # user would read as a stopped plant: at --speed 50 a 5 s gap is 100 ms of wall time, far above a quiet
    # machine's scheduling delays.
    steps = [b - a for a, b in zip(t_s, t_s[1:])]
    assert 20 <= len(t_s) <= 40 and min(steps) > 0.9, t_s
    assert t_s[0] <= 3.0 and t_s[-1] >= 36.0 and max(steps) <= 5.0, t_s


@pytest.mark.slow
@pytest.mark.parametrize("stop", ["SIGINT", "SIGTERM"])
def test_stopping_the_plant_closes_its_pty_as_an_unplug(stop, tmp_path):
    """docs/drivers/hil.md: "Stopping the plant (Ctrl-C or SIGTERM) closes the pty: this is unplugging the modules":
    a port held open on the pty's far end reads EOF or EIO once `qtsd plant` has stopped (the master side is gone,
    as a USB-RS485 adapter pulled out), and the plant exits 0 without a traceback. Ctrl-C is SIGINT (POSIX's
    terminal interrupt character, INTR)."""
    import errno
    import os
    import signal
    import subprocess
    import sys

    proc = subprocess.Popen([sys.executable, "-m", "qtsd.cli", "plant", "--pty", "--speed", "10"], cwd=tmp_path,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))  # as a terminal's job
    try:
        port = proc.stdout.readline().strip()
        assert port.startswith("/dev/pts/"), proc.stderr.read()
        fd = os.open(port, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)  # a plant still serving: EAGAIN, no hang
        proc.send_signal(getattr(signal, stop))
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    try:
        assert proc.returncode == 0 and "Traceback" not in err, err
        try:
            unplugged = os.read(fd, 1) == b""
        except OSError as e:  # Linux: EIO on a pty whose master is closed
            unplugged = e.errno == errno.EIO
        assert unplugged
    finally:
        os.close(fd)
