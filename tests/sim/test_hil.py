"""Hardware-in-the-loop dry run: `qtsd plant --pty` on one end of a real pseudo-terminal, `qtsd run` with
the adam driver on the other, both 50x faster than real time, and an unplug in the middle.

The emulated ADAM-4024 speaks either watchdog dialect of the manual (Advantech ADAM 4000 Series User's
Manual, ADAM-4024 Command Review p. 6-21: $AAXnnnn/$AAY in edition [A], $AAX0nnnn/$AAX1 in [B]); the
ADAM-4017+ range codes are those of p. 4-16 (07 = 4-20 mA, 08 = +-10 V). Checksums are on (lab-adam.toml)."""

from __future__ import annotations

import contextlib
import math
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from helpers import warm
from helpers.service_harness import ROOT, DaemonProcess, events_of, read_log

pytestmark = pytest.mark.slow  # starts processes or waits on the wall clock (tests/helpers/lanes.py)

SPEED = 50.0


def _plant(tmp_path: Path, config: Path, link: Path, log: Path, *options: str) -> subprocess.Popen:
    proc = warm.popen(
        [sys.executable, "-m", "qtsd.cli", "plant", "--pty", "--link", str(link), "--config", str(config),
         "--speed", str(SPEED), "--log", str(log), "--duration-s", "100000", *options,
         str(ROOT / "config" / "scenarios" / "paper-table2.toml")],
        env=dict(os.environ, PYTHONPATH=str(ROOT)), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    first = proc.stdout.readline()  # the pty's path, printed once it is serving
    assert first.startswith("/dev/"), proc.stderr.read()
    deadline = time.monotonic() + 10
    while not link.is_symlink():
        assert time.monotonic() < deadline
        time.sleep(0.02)
    return proc


def _stop(proc: subprocess.Popen) -> None:
    proc.terminate()
    proc.wait(10)


def _config(tmp_path: Path, link: Path, **driver) -> Path:
    lab = (ROOT / "config" / "lab-adam.toml").read_text().replace('port = "/dev/ttyUSB0"', f'port = "{link}"')
    for key, value in driver.items():
        lab = re.sub(rf"^{key} = .*$", f"{key} = {value}", lab, flags=re.M)
    config = tmp_path / "hil.toml"
    config.write_text(lab + '\n[service]\ninitial_setpoint_m = [0.0935, 0.0675]\n')
    return config


@contextlib.contextmanager
def _rig(tmp_path: Path, *plant_options: str, **driver):
    """`qtsd plant --pty` with ``plant_options`` and `qtsd run --hil-dry-run` on its pty (``driver``: keys of
    lab-adam.toml's [driver] to change), the daemon ready; both stopped at the end, whatever happened.
    Yields the rig: link, config, plant_log, plant (the one running) and d (the daemon)."""
    link = tmp_path / "ttyQTSD"
    config = _config(tmp_path, link, **driver)
    rig = SimpleNamespace(link=link, config=config, plant_log=tmp_path / "plant.mcap")
    rig.plant = _plant(tmp_path, config, link, rig.plant_log, *plant_options)
    try:
        rig.d = DaemonProcess(tmp_path, config=str(config), speed=SPEED, args=("--hil-dry-run",))
        try:
            rig.d.wait_ready()
            yield rig
        finally:
            rig.d.kill()
    finally:
        _stop(rig.plant)


def _unplug_and_plug_back(tmp_path: Path, rig: SimpleNamespace, dialect: str) -> None:
    """Stop the rig's plant (the modules vanish), check the daemon goes safe and keeps running, start the
    plant again (rig.plant) and wait for the daemon to control again."""
    d = rig.d
    _stop(rig.plant)  # unplugged: the modules vanish
    unplugged = time.monotonic()
    # The modules are gone, so no write of the safe state can be acknowledged: the daemon says so.
    while d.ctl({"cmd": "status"})["output_mode"] != "safe_unconfirmed":
        assert time.monotonic() - unplugged < 1.0, "safe not asked for within a cycle or so of the unplug"
        time.sleep(0.01)
    status = d.ctl({"cmd": "status"})
    assert status["fault"] and "adam" in status["fault"] and "outputs_unconfirmed" in status["alarms"]
    time.sleep(1.0)  # 50 s of plant time without the plant: the loop keeps its period
    assert d.proc.poll() is None
    rig.plant = _plant(tmp_path, rig.config, rig.link, tmp_path / "plant2.mcap", "--watchdog-dialect", dialect)  # in
    back = time.monotonic()
    while d.ctl({"cmd": "status"})["output_mode"] != "auto":
        assert time.monotonic() - back < 10.0, d.stderr()
        time.sleep(0.05)


def _check_the_unplug_in_the_log(log: dict) -> None:
    cycles = log["/qtsd/cycle"]
    failed = [c for c in cycles if c["fault"]]
    assert failed and all(c["mode"] == "safe_unconfirmed" and all(map(math.isnan, c["output_v"])) for c in failed), \
        [(c["t_s"], c["mode"], c["output_v"], c["fault"][:60]) for c in failed
         if not (c["mode"] == "safe_unconfirmed" and all(map(math.isnan, c["output_v"])))]
    assert events_of(log, "driver_closed") and events_of(log, "reconnect")
    assert cycles[-1]["mode"] == "auto" and cycles[-1]["fault"] is None


def test_adam_driver_over_a_pty_tracks_a_setpoint_change_and_survives_an_unplug(tmp_path):
    dialect = "X0X1"  # the emulator's default; the other one: the next test
    with _rig(tmp_path, "--watchdog-dialect", dialect) as rig:
        d = rig.d
        d.wait_plant_time(500)
        assert d.ctl({"cmd": "setpoint", "h2_m": 0.110, "h4_m": 0.080})["ok"]
        moved = d.ctl({"cmd": "status"})["t_s"]
        d.wait_plant_time(moved + 600)
        _unplug_and_plug_back(tmp_path, rig, dialect)
        d.stop()
    log = read_log(d.log)
    plant_states = read_log(rig.plant_log)["/qtsd/sim/plant"]
    # tracking, judged on the plant side's true levels over the last 100 s before the unplug
    t_end = plant_states[-1]["t_s"]
    last = np.array([p["levels_m"] for p in plant_states if t_end - 100 <= p["t_s"] <= t_end])
    offsets_mm = (np.abs(last[:, 1] - 0.110).mean() * 1e3, np.abs(last[:, 3] - 0.080).mean() * 1e3)
    print(f"HIL, watchdog dialect {dialect}: mean |h2 - r2| = {offsets_mm[0]:.3f} mm, "
          f"|h4 - r4| = {offsets_mm[1]:.3f} mm")
    assert offsets_mm[0] < 0.5 and offsets_mm[1] < 0.5
    _check_the_unplug_in_the_log(log)
    # A figure, not a test (timings on a shared machine are not): the exchanges against the 80 ms period.
    cycles = log["/qtsd/cycle"]
    print(f"HIL, watchdog dialect {dialect}: longest read {max(c['read_s'] for c in cycles if not c['fault']):.3f} s")


def test_in_the_other_watchdog_dialect_the_pumps_stay_fed_until_an_unplug_and_again_after_it(tmp_path):
    """The dialect is used where the driver arms the 4024's watchdog, at its open and at each reopen (frame by
    frame: tests/drivers/test_adam_protocol.py); here, over the pty, no watchdog trip stops the pumps before
    the unplug, and the daemon controls again after it. The setpoint change is the test above's."""
    dialect = "XY"
    with _rig(tmp_path, "--watchdog-dialect", dialect) as rig:
        d = rig.d
        d.wait_plant_time(200)
        _unplug_and_plug_back(tmp_path, rig, dialect)
        d.wait_plant_time(d.ctl({"cmd": "status"})["t_s"] + 100)
        d.stop()
    for n, side in enumerate((read_log(rig.plant_log), read_log(tmp_path / "plant2.mcap"))):  # before the unplug, after
        states = side["/qtsd/sim/plant"]
        # the plant side's own record (its clock, not the daemon's): while the daemon drove both pumps, no trip
        driven = [p["t_s"] for p in states if min(p["flow_m3s"]) > 0]
        assert driven and not [e for e in events_of(side, "watchdog_tripped") if e["t_s"] <= driven[-1]], n
        if n == 0:  # and the pumps ran until the unplug (the plant's last state); the second plant outlives the daemon
            assert states[-1]["t_s"] - driven[-1] < 10.0, (states[-1]["t_s"], driven[-1])
    _check_the_unplug_in_the_log(read_log(d.log))


def test_against_a_4017_left_on_the_10_v_range_qtsd_run_refuses_to_start_with_one_line(tmp_path):
    link = tmp_path / "ttyQTSD"
    config = _config(tmp_path, link)
    plant = _plant(tmp_path, config, link, tmp_path / "plant.mcap", "--input-range", "08")
    try:
        run = warm.run([sys.executable, "-m", "qtsd.cli", "run", str(config), "--speed", str(SPEED),
                              "--hil-dry-run", "--socket", str(tmp_path / "ctl.sock"),
                              "--log", str(tmp_path / "r.mcap")],
                             env=dict(os.environ, PYTHONPATH=str(ROOT)), capture_output=True, text=True, timeout=60)
    finally:
        _stop(plant)
    lines = run.stderr.strip().splitlines()
    assert run.returncode == 2 and len(lines) == 1, run.stderr
    assert "ADAM-4017+ at 01 channel 0 is on range 08 (+-10 V); qtsd needs range 07 (4-20 mA)" in lines[0]


@pytest.mark.parametrize("late_module", ["both", "4024"])
def test_with_late_replies_the_pumps_reach_their_safe_value_within_the_4024_watchdog_time(tmp_path, late_module):
    # Issue 10.5: replies later than timeout_s; the reconnect probes must not keep the 4024's watchdog fed
    # while the last output it holds is unconfirmed. 1.0 s is later than all three tries of an exchange.
    # With only the 4024 late, a reopen's probe of the 4017+ succeeds, and the next would address the 4024.
    late_s = 1.0
    watchdog_s, timeout_s, retries = 1.0, 0.2, 2  # lab-adam.toml's timeout_s and retries
    with _rig(tmp_path, "--late-replies-s", str(late_s), "--late-module", late_module,
              host_watchdog_s=watchdog_s) as rig:
        rig.d.wait_plant_time(100)
        rig.plant.send_signal(signal.SIGUSR1)  # the faults begin
        time.sleep(6.0)  # 300 s of plant time with every reply late
        rig.d.stop()
    plant_side = read_log(rig.plant_log)
    faults_from_s = events_of(plant_side, "faults_on")[0]["t_s"]
    # The last frame the 4024 hears before the driver holds off is at most one failing cycle after the
    # faults began: a read and a write, each (retries + 1) x timeout_s of wall time. Then its watchdog.
    bound_s = faults_from_s + SPEED * (2 * (retries + 1) * timeout_s + watchdog_s + 0.5)
    states = [p for p in plant_side["/qtsd/sim/plant"] if p["t_s"] > faults_from_s]
    first_safe = next((p["t_s"] for p in states if p["flow_m3s"] == [0.0, 0.0]), None)
    tripped = [e["t_s"] for e in events_of(plant_side, "watchdog_tripped") if e["t_s"] > faults_from_s]
    print(f"HIL, replies of {late_module} {late_s:g} s late: pumps stopped "
          f"{(first_safe - faults_from_s) / SPEED if first_safe else float('nan'):.2f} s (wall) after the faults began; "
          f"4024 watchdog {'tripped' if tripped else 'did not trip'}; bound {(bound_s - faults_from_s) / SPEED:.1f} s")
    late = [p for p in states if p["t_s"] > bound_s]
    assert late and all(p["flow_m3s"] == [0.0, 0.0] for p in late), [(p["t_s"], p["flow_m3s"]) for p in states]
