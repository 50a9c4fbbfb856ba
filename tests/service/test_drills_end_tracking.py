"""Issue 19's word on the shipped drills under the daemon: `qtsd run --scenario ... --speed 50` on the
simulated plant, with the operator setting the drill's setpoint (the daemon ignores a scenario's
setpoints: see the drill's own comment), ends within 0.5 mm of it (signed mean of the true level over
the last 100 s), with no trip and no tank past its trip level, and with nobody acknowledging or
resetting anything. The dry runs of the same drills: tests/sim/test_faults_that_end.py."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from helpers.service_harness import DaemonProcess, read_log
from qtsd.config import Config
from qtsd.scenario import load_scenario

SCENARIOS = Path(__file__).resolve().parents[2] / "config" / "scenarios"
PERIOD_S = 4.0


DRILLS = ["fault-drill", "sensor-faults"]


@pytest.fixture(scope="module")
def drills(tmp_path_factory):
    """Both drills' daemons, started together: each waits on the wall clock (duration_s / 50) with the
    machine mostly idle, so the two runs overlap instead of following each other. Each is its own
    `qtsd run` with its own socket and log; the operator sets each drill's setpoint as soon as it is up."""
    started = {}
    try:
        for name in DRILLS:
            path = SCENARIOS / f"{name}.toml"
            scenario = load_scenario(path)
            cycles = int(scenario.duration_s / PERIOD_S)
            d = DaemonProcess(tmp_path_factory.mktemp(name), scenario=str(path), speed=50.0,
                              args=("--cycles", str(cycles)))
            started[name] = (d, scenario)
        for d, scenario in started.values():
            d.wait_ready()
            (setpoint,) = scenario.setpoint  # each drill holds one setpoint
            assert d.ctl({"cmd": "setpoint", "h2_m": setpoint.h2_m, "h4_m": setpoint.h4_m})["ok"]
        yield started
    finally:
        for d, _ in started.values():
            d.kill()


@pytest.mark.slow
@pytest.mark.parametrize("name", DRILLS)
def test_a_shipped_drill_ends_tracking_under_the_daemon_at_speed_50(drills, name):
    d, scenario = drills[name]
    (setpoint,) = scenario.setpoint
    d.proc.wait(timeout=scenario.duration_s / 50.0 * 4 + 60)  # --cycles: it stops by itself
    log = read_log(d.log)
    plant, cycles_logged = log["/qtsd/sim/plant"], log["/qtsd/cycle"]
    t = np.array([p["t_s"] for p in plant])
    levels = np.array([p["levels_m"] for p in plant])
    last = t >= t[-1] - 100.0
    offsets_m = levels[last][:, [1, 3]].mean(axis=0) - [setpoint.h2_m, setpoint.h4_m]
    assert np.all(np.abs(offsets_m) <= 0.0005), offsets_m
    trip_m = np.array(Config().safety.trip_level_m)
    assert np.all(levels.max(axis=0) < trip_m), levels.max(axis=0)
    assert not any(c["trips"] for c in cycles_logged)
    assert not [e for e in log["/qtsd/event"] if e["kind"] == "command" and e.get("data", {}).get("command") != "setpoint"]
