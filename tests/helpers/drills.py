"""The shipped drills under the daemon, run once a session and read by every test that asserts on them.

Issue 19's run: `qtsd run --scenario config/scenarios/<drill>.toml --speed 50 --cycles <duration_s / 4>` on
the simulated plant, with the operator setting the drill's setpoint through the control socket as soon as
the daemon is up (the daemon ignores a scenario's setpoints: see the drill's own comment), and nobody
acknowledging or resetting anything afterwards. Both drills start together: each waits on the wall clock
(duration_s / 50) with the machine mostly idle, so the two runs overlap instead of following each other.
Each is its own `qtsd run` with its own socket and log.

Read by tests/service/test_drills_end_tracking.py (each drill ends tracking) and tests/service/test_service.py
(the fault drill's alarms, safe outputs and recoveries): one run of the fault drill, where each test used to
start its own (18 s of wall time at --speed 100).

The daemons spend their 36 s waiting on the wall clock (1.7 % of a core each, measured at load 9), so the session's other
long run is made while they wait: tests/helpers/weekend.py starts them (shipped_drills()) before its three
days' dry run, which keeps this process's core busy for about as long, and the drills' tests later find them
done. Neither run's result depends on the other: the dry run is on a virtual clock and seeded, and the
drills are judged on plant time (a deadline a daemon skipped is in its log, and the next cycle counts it).
"""

from __future__ import annotations

import atexit
import tempfile
from dataclasses import dataclass
from pathlib import Path

from helpers.service_harness import DaemonProcess, read_log

SCENARIOS = Path(__file__).resolve().parents[2] / "config" / "scenarios"
DRILLS = ("fault-drill", "sensor-faults")
SPEED = 50.0  # issue 19's Done-when: "under qtsd run --speed 50"
PERIOD_S = 4.0


@dataclass
class Drill:
    daemon: DaemonProcess
    scenario: object  # qtsd.scenario.Scenario
    _log: dict | None = None

    def finished_log(self) -> dict[str, list[dict]]:
        """The run's log once the daemon has stopped by itself (--cycles), read once (service_harness.read_log)."""
        if self._log is None:
            self.daemon.proc.wait(timeout=self.scenario.duration_s / SPEED * 4 + 60)
            self._log = read_log(self.daemon.log)
        return self._log


_started: dict[str, Drill] = {}


def shipped_drills() -> dict[str, Drill]:
    """Both drills' daemons, started once a session (the first call) and given their setpoints; killed at the
    session's end (the conftest's shipped_drills fixture, or atexit) if still running."""
    if not _started:
        _started.update(start_drills(lambda name: Path(tempfile.mkdtemp(prefix=f"qtsd-{name}-"))))
        atexit.register(stop_drills, _started)
    return _started


def start_drills(mktemp) -> dict[str, Drill]:
    """Both drills' daemons, started and given their setpoints; ``mktemp(name)`` makes a directory for each.
    The caller kills them (stop_drills) however the tests end."""
    from qtsd.scenario import load_scenario

    started: dict[str, Drill] = {}
    try:
        for name in DRILLS:
            path = SCENARIOS / f"{name}.toml"
            scenario = load_scenario(path)
            cycles = int(scenario.duration_s / PERIOD_S)
            started[name] = Drill(DaemonProcess(mktemp(name), scenario=str(path), speed=SPEED,
                                                args=("--cycles", str(cycles))), scenario)
        for drill in started.values():
            drill.daemon.wait_ready()
            (setpoint,) = drill.scenario.setpoint  # each drill holds one setpoint
            assert drill.daemon.ctl({"cmd": "setpoint", "h2_m": setpoint.h2_m, "h4_m": setpoint.h4_m})["ok"]
    except BaseException:
        stop_drills(started)
        raise
    return started


def stop_drills(drills: dict[str, Drill]) -> None:
    for drill in drills.values():
        drill.daemon.kill()
