"""Hardware-in-the-loop dry run: `qtsd plant --pty` on one end of a real pseudo-terminal, `qtsd run` with
the adam driver on the other, both 50x faster than real time, and an unplug in the middle."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from service_harness import ROOT, DaemonProcess, events_of, read_log

SPEED = 50.0


def _plant(tmp_path: Path, config: Path, link: Path, log: Path) -> subprocess.Popen:
    proc = subprocess.Popen(
        [sys.executable, "-m", "qtsd.cli", "plant", "--pty", "--link", str(link), "--config", str(config),
         "--speed", str(SPEED), "--log", str(log), "--duration-s", "100000",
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


def test_adam_driver_over_a_pty_tracks_a_setpoint_change_and_survives_an_unplug(tmp_path):
    link = tmp_path / "ttyQTSD"
    lab = (ROOT / "config" / "lab-adam.toml").read_text().replace('port = "/dev/ttyUSB0"', f'port = "{link}"')
    config = tmp_path / "hil.toml"
    config.write_text(lab + '\n[service]\ninitial_setpoint_m = [0.0935, 0.0675]\n')
    plant_log = tmp_path / "plant.mcap"
    plant = _plant(tmp_path, config, link, plant_log)
    d = DaemonProcess(tmp_path, config=str(config), speed=SPEED, args=("--hil-dry-run",))
    try:
        d.wait_ready()
        d.wait_plant_time(500)
        assert d.ctl({"cmd": "setpoint", "h2_m": 0.110, "h4_m": 0.080})["ok"]
        moved = d.ctl({"cmd": "status"})["t_s"]
        d.wait_plant_time(moved + 600)
        _stop(plant)  # unplugged: the modules vanish
        unplugged = time.monotonic()
        # The modules are gone, so no write of the safe state can be acknowledged: the daemon says so.
        while d.ctl({"cmd": "status"})["output_mode"] != "safe_unconfirmed":
            assert time.monotonic() - unplugged < 1.0, "safe not asked for within a cycle or so of the unplug"
            time.sleep(0.01)
        status = d.ctl({"cmd": "status"})
        assert status["fault"] and "adam" in status["fault"] and "outputs_unconfirmed" in status["alarms"]
        time.sleep(1.0)  # 50 s of plant time without the plant: the loop keeps its period
        assert d.proc.poll() is None
        plant = _plant(tmp_path, config, link, tmp_path / "plant2.mcap")  # plugged back in
        back = time.monotonic()
        while d.ctl({"cmd": "status"})["output_mode"] != "auto":
            assert time.monotonic() - back < 10.0, d.stderr()
            time.sleep(0.05)
        d.stop()
    finally:
        d.kill()
        _stop(plant)
    log = read_log(d.log)
    plant_states = read_log(plant_log)["/qtsd/sim/plant"]
    # tracking, judged on the plant side's true levels over the last 100 s before the unplug
    t_end = plant_states[-1]["t_s"]
    last = np.array([p["levels_m"] for p in plant_states if t_end - 100 <= p["t_s"] <= t_end])
    assert np.abs(last[:, 1] - 0.110).mean() < 0.5e-3 and np.abs(last[:, 3] - 0.080).mean() < 0.5e-3
    cycles = log["/qtsd/cycle"]
    failed = [c for c in cycles if c["fault"]]
    assert failed and all(c["mode"] == "safe_unconfirmed" and not any(c.get("output_v") or []) for c in failed)
    assert events_of(log, "driver_closed") and events_of(log, "reconnect")
    assert cycles[-1]["mode"] == "auto" and cycles[-1]["fault"] is None
    assert max(c["read_s"] for c in cycles if not c["fault"]) < 0.05  # serial exchanges fit the 80 ms period
