"""A `qtsd run` process that loses the CPU: a real SIGSTOP and SIGCONT against the daemon on the simulated plant.

The red team (issue 20, section 3) stopped the daemon for 0.5 s at --speed 400,
the highest speed docs/operating.md then named: 204 s of plant time with the pumps at full flow,
T1 and T3 overflowing at 200 mm and high-high trips latched. In a rehearsal
that is an artefact of a busy computer, so above speed 1 the simulated plant
waits for the loop; at speed 1 it follows the wall clock, so a stall there is
the real fault it would be on the rig.

Each test starts the real daemon with a real notify socket (as systemd runs
it: READY=1, WATCHDOG=1), stops it with os.kill(pid, SIGSTOP), continues it
with SIGCONT, and reads its MCAP log with qtsd's reader.
"""

from __future__ import annotations

import os
import signal
import socket
import time

import pytest

from qtsd.recording.reader import read_run

PERIOD_S = 4.0  # the built-in configuration's controller.period_s
TANK_HEIGHT_M = 0.20  # model.tank_height_m: water above it has overflowed
TRIP_LEVEL_M = 0.195  # safety.trip_level_m
FLOW_MAX_M3S = 13.85e-6  # limits.flow_max_m3s
# The red team's state: the pumps at full flow while the tanks fill. Empty tanks (40 mm) and the
# far setpoint of issue 12 (h2 142.5 mm, h4 100 mm) keep both pumps at their limit for the first
# minute; 200 s of that fills T1 and T3 to the top.
SCENARIO = """duration_s = 100000.0
seed = 1
[plant]
initial_levels_m = [0.04, 0.04, 0.04, 0.04]
sensor_noise_std_m = 0.0005
"""
CONFIG = "[service]\ninitial_setpoint_m = [0.1425, 0.100]\n"


class Notify:
    """The service manager's end of NOTIFY_SOCKET (sd_notify(3)): a datagram socket the daemon writes to."""

    def __init__(self, path):
        self.path = path
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(str(path))
        self.sock.settimeout(30)

    def env(self) -> dict:
        return {"NOTIFY_SOCKET": str(self.path), "WATCHDOG_USEC": "30000000"}

    def wait_for(self, what: str) -> float:
        """Block until a message holding ``what`` arrives; when it did, on the monotonic clock."""
        while what not in self.sock.recv(4096).decode():
            pass
        return time.monotonic()

    def drain(self) -> None:
        """Forget what was sent so far: the next wait_for sees only what comes after."""
        self.sock.setblocking(False)
        try:
            while True:
                self.sock.recv(4096)
        except BlockingIOError:
            pass
        self.sock.settimeout(30)

    def close(self) -> None:
        self.sock.close()


def _start(daemon_factory, tmp_path, speed: float):
    (tmp_path / "qtsd.toml").write_text(CONFIG)
    (tmp_path / "fill.toml").write_text(SCENARIO)
    notify = Notify(tmp_path / "notify.sock")
    # A forked daemon (tests/helpers/warm.py), as elsewhere. Issue 23: the speed-1 test failed forked (3 runs
    # in 40) and fresh (8 in 40) at load 2.6-13.5: traced, each time the SIGSTOP landed just after the loop's
    # checkpoint read the wall at the end of cycle 0, so its SIGCONT went to the span before and the 10 s to
    # the next: "cycle 1 started 6.011 s late" and no stall (the wakeup socket was the same in every run).
    # The loop's race, fixed in LoopGauge.checkpoint: 30 of 30 passed forked and 30 of 30 fresh (load 3.8-13.5,
    # 2-core sandbox, 2026-12-21); tests/runtime/test_runner_stall.py stops the loop at every point of a cycle.
    d = daemon_factory(config=tmp_path / "qtsd.toml", scenario=tmp_path / "fill.toml", speed=speed,
                       extra_env=notify.env())
    ready_at = notify.wait_for("READY=1")
    return d, notify, ready_at


def _stop_for(d, notify, seconds: float) -> None:
    """SIGSTOP, then SIGCONT ``seconds`` later; returns once the loop has finished a cycle after it."""
    os.kill(d.proc.pid, signal.SIGSTOP)
    time.sleep(seconds)
    notify.drain()
    os.kill(d.proc.pid, signal.SIGCONT)
    notify.wait_for("WATCHDOG=1")


@pytest.mark.slow
@pytest.mark.parametrize("stop_s", [0.5, 5.0])
def test_a_sigstop_at_the_highest_speed_trips_nothing_and_is_logged_as_a_stall(daemon_factory, tmp_path, stop_s):
    speed = 400.0
    d, notify, _ = _start(daemon_factory, tmp_path, speed)
    status = d.wait_plant_time(20.0)
    # the red team's state: both pumps at full flow
    assert min(status["pump_flow_m3s"]) > 0.9 * FLOW_MAX_M3S, status
    _stop_for(d, notify, stop_s)  # before: stop_s * 400 s of plant time at full flow
    resumed = d.ctl({"cmd": "status"})
    d.wait_plant_time(resumed["t_s"] + 10 * PERIOD_S)
    status = d.ctl({"cmd": "status"})
    d.stop()
    notify.close()
    assert d.proc.returncode == 0, d.stderr()
    assert status["trips"] == [] and status["output_mode"] == "auto", status
    run = read_run(d.log)
    # no overflow and no trip: the true levels of the simulated plant, seen from the plant's side
    highest_m = [max(p["levels_m"][i] for p in run.plant) for i in range(4)]
    assert max(highest_m) < TRIP_LEVEL_M < TANK_HEIGHT_M, highest_m
    assert not [e for e in run.events if e["kind"] == "trip"]
    assert not [c for c in run.cycles if c["mode"] != "auto"]  # nor a safe state for a stale cycle
    # the stall in the log, with its length in wall and plant seconds
    # (a machine as loaded as the test machine can be may add stalls of its own: not scheduled)
    stalls = [e for e in run.events if e["kind"] == "stall" and e["data"]["wall_s"] >= 0.9 * stop_s]
    assert stalls, [e["detail"] for e in run.events if e["kind"] == "stall"]
    stall = max(stalls, key=lambda e: e["data"]["wall_s"])
    data = stall["data"]
    assert data["plant_s"] == pytest.approx(data["wall_s"] * speed)
    # the plant waited: what the wall clock passed at the speed, less at most the period it ran on
    assert data["held_s"] >= data["plant_s"] - 2 * PERIOD_S
    assert f"stopped or not scheduled for {data['wall_s']:.3f} s" in stall["detail"]
    # every cycle after it in order, one period apart in plant time: the rehearsal went on where it was
    after = [c for c in run.cycles if c["t_s"] >= stall["t_s"]]
    assert after and all(b["t_s"] - a["t_s"] == pytest.approx(PERIOD_S) for a, b in zip(after, after[1:]))
    assert all(c["skipped_deadlines"] == 0 for c in run.cycles)
    # the overrun alarm raised in the stall's cycle (logged with the next one) names the stall, never
    # "recording it"; it is logged when it was not already on from a cycle before
    overruns = [e["detail"] for e in run.events if e["kind"] == "alarm" and e["detail"].startswith("cycle_overrun")
                and e["t_s"] == stall["t_s"] + PERIOD_S]
    assert all("the process was stopped or not scheduled" in a for a in overruns), overruns
    (stall_cycle,) = [c for c in run.cycles if c["t_s"] == stall["t_s"]]
    if "cycle_overrun" not in stall_cycle["alarms"]:  # off before: raised now, so logged
        assert overruns


@pytest.mark.slow
def test_at_speed_1_the_plant_follows_the_wall_clock_through_a_stall(daemon_factory, tmp_path):
    # 10 s stopped: the loop may sleep through up to a period of it (its wait for the next deadline), and
    # the rest, 6 s or more, is longer than the 4 s period: the loop misses a deadline, as it would on the rig
    stop_s = 10.0
    d, notify, ready_at = _start(daemon_factory, tmp_path, 1.0)
    notify.wait_for("WATCHDOG=1")  # a cycle ran
    _stop_for(d, notify, stop_s)
    notify.wait_for("WATCHDOG=1")  # a whole cycle after the stall
    stopped_at = time.monotonic()
    d.stop()
    notify.close()
    assert d.proc.returncode == 0, d.stderr()
    run = read_run(d.log)
    # The plant's clock is the wall's: the daemon started it before READY and read it last after SIGTERM,
    # on the same CLOCK_MONOTONIC as this test. So the last plant time is at least the wall time from
    # READY to SIGTERM, however loaded the machine, and the 10 s stop is in it: a plant that waited for
    # the loop would be 6 s or more short.
    assert run.plant[-1]["t_s"] >= stopped_at - ready_at
    (stall,) = [e for e in run.events if e["kind"] == "stall"]
    data = stall["data"]
    assert data["wall_s"] >= stop_s - PERIOD_S and data["held_s"] == 0.0 and data["plant_s"] == data["wall_s"]
    assert "the plant ran on without the loop" in stall["detail"]
    # the records show the gap in plant time, and the deadlines it passed are skipped, not caught up
    cycles = run.cycles
    assert max(b["t_s"] - a["t_s"] for a, b in zip(cycles, cycles[1:])) >= stop_s - PERIOD_S
    assert sum(c["skipped_deadlines"] for c in cycles) >= 1
    (alarm,) = [e["detail"] for e in run.events if e["kind"] == "alarm" and e["detail"].startswith("cycle_overrun")]
    assert "the process was stopped or not scheduled for" in alarm and "deadline(s) skipped" in alarm, alarm
