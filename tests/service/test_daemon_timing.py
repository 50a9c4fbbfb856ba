"""The loop's own account of its timing: overruns, skipped deadlines and why, in the log and the status.

The daemon runs in-process here (the real loop, recorder, safety layer and
simulated plant) so that one cycle can be made to take too long, or to
start too late, exactly once.
"""

from __future__ import annotations

import os
import signal
import subprocess
import time

import pytest

from drivers import make_driver
from qtsd.config import load_config
from qtsd.cli.ctl import format_status
from qtsd.service.journal import configure
from qtsd.scenario import DEFAULT_SCENARIO
from qtsd.service.daemon import Daemon, Options
from helpers.service_harness import events_of, read_log

SPEED = 100.0  # the 4 s period in 40 ms of wall time
PERIOD_WALL_S = 4.0 / SPEED
SLOW_CYCLE = 5


class SlowOnce:
    """The simulated DAQ, whose read in one cycle hangs for ``hang_s`` (a USB retry, a stalled bus)."""

    def __init__(self, driver, hang_s: float):
        self._driver, self._hang_s, self._reads = driver, hang_s, 0

    def read_channels_v(self):
        self._reads += 1
        if self._reads == SLOW_CYCLE + 2:  # the start-up check reads once before cycle 0
            time.sleep(self._hang_s)
        return self._driver.read_channels_v()

    def __getattr__(self, name):
        return getattr(self._driver, name)


def _daemon(tmp_path, hang_s: float = 0.0, cycles: int = 12, config=None, paced: bool = False) -> Daemon:
    """Unpaced by default: the plant runs on the wall clock, as a real one does (and `qtsd plant --speed`
    behind --hil-dry-run), so a late cycle skips deadlines. ``paced``: the simulated plant of `qtsd run --speed`."""
    config = config or load_config(None)
    holder: dict = {}
    driver = make_driver(config, DEFAULT_SCENARIO, lambda: holder["daemon"].plant_time_s())
    options = Options(speed=SPEED, log_path=str(tmp_path / "run.mcap"), socket_path=str(tmp_path / "s.sock"),
                      max_cycles=cycles, paced=paced)
    journal = open(tmp_path / "journal.jsonl", "w")
    daemon = holder["daemon"] = Daemon(config, SlowOnce(driver, hang_s), options, configure(journal), {"mode": "test"})
    daemon._journal_file = journal
    return daemon


def _overrun_alarms(log, k: int) -> list[str]:
    return [e["detail"] for e in events_of(log, "alarm") if e["detail"].startswith(f"cycle_overrun: cycle {k} ")]


def _run(daemon: Daemon) -> dict:
    try:
        daemon.start()
        daemon.run()
        status = daemon.status()
    finally:
        daemon.shutdown()
        daemon._journal_file.close()
    return status


def test_a_cycle_longer_than_the_period_is_logged_overrun_and_its_skipped_deadlines_counted(tmp_path):
    hang_s = 2.5 * PERIOD_WALL_S
    daemon = _daemon(tmp_path, hang_s=hang_s)
    status = _run(daemon)
    log = read_log(tmp_path / "run.mcap")
    cycles = {c["cycle"]: c for c in log["/qtsd/cycle"]}
    slow = cycles[SLOW_CYCLE]
    # before: no record ever had overrun = true, even a 1.40 s cycle against a 1 s period
    assert slow["cycle_s"] >= hang_s and slow["overrun"] is True
    # it ended 1.5+ periods after the next deadline: deadlines k+1 and k+2 (and a third, if the loaded
    # machine added 20 ms) are skipped, never caught up
    after = min(k for k in cycles if k > SLOW_CYCLE)
    skipped = after - SLOW_CYCLE - 1
    assert skipped >= 2 and cycles[after]["skipped_deadlines"] == skipped
    # every gap in the cycle numbers is counted, in the records and in the status (a loaded machine may add some)
    numbers = sorted(cycles)
    gaps = {b: b - a - 1 for a, b in zip(numbers, numbers[1:]) if b - a > 1}
    assert {k: c["skipped_deadlines"] for k, c in cycles.items() if c["skipped_deadlines"]} == gaps
    total = sum(gaps.values())
    assert status["deadlines_skipped"] == total
    assert f"deadlines      {total} skipped since start" in format_status(status)  # what `qtsd ctl status` prints
    (alarm,) = _overrun_alarms(log, SLOW_CYCLE)
    assert f"cycle {SLOW_CYCLE} took 0.1" in alarm and f"longer than the {PERIOD_WALL_S:g} s period" in alarm
    assert f"{skipped} deadline(s) skipped" in alarm
    assert f"{total} deadline(s) skipped" in events_of(log, "stop")[0]["detail"]
    journal = (tmp_path / "journal.jsonl").read_text()  # the journal says it too
    assert "cycle_overrun" in journal


def test_a_late_start_is_named_as_such_not_as_a_long_cycle(tmp_path):
    daemon = _daemon(tmp_path)
    wait = daemon._wait_until
    late_s = 1.5 * PERIOD_WALL_S

    def woken_late(deadline):  # the machine wakes the loop late once (a busy core, a blocked page fault)
        wait(deadline)
        if daemon.k == SLOW_CYCLE:
            time.sleep(late_s)

    daemon._wait_until = woken_late
    _run(daemon)
    log = read_log(tmp_path / "run.mcap")
    cycles = {c["cycle"]: c for c in log["/qtsd/cycle"]}
    late = cycles[SLOW_CYCLE]
    assert late["start_error_s"] >= late_s and late["cycle_s"] < PERIOD_WALL_S and late["overrun"] is True
    (alarm,) = _overrun_alarms(log, SLOW_CYCLE)
    # before: "a cycle took 0.001 s, longer than the period"
    # the figure is the record's own (below), not a digit pattern: a loaded machine may wake it 0.1 s late
    assert f"cycle {SLOW_CYCLE} started " in alarm and "s late" in alarm and "longer than" not in alarm, alarm
    assert float(alarm.split("started ")[1].split(" s late")[0]) == pytest.approx(late["start_error_s"], abs=1e-3)


def _relinearising_daemon(tmp_path) -> Daemon:
    """The daemon with model.linearisation = "target", started with the far setpoint of issue 12."""
    from qtsd.config import parse_config

    data = load_config(None).model_dump()
    data["model"]["linearisation"] = "target"
    data["service"]["initial_setpoint_m"] = [0.1425, 0.100]
    return _daemon(tmp_path, config=parse_config(data))


def test_the_daemon_rebuilds_between_cycles_and_logs_how_long_that_took(tmp_path):
    _run(_relinearising_daemon(tmp_path))
    cycles = read_log(tmp_path / "run.mcap")["/qtsd/cycle"]
    assert all(isinstance(c["between_cycles_s"], float) and c["between_cycles_s"] >= 0.0 for c in cycles)
    switched = [c for c in cycles if c["relinearised"]]
    assert switched, "the far setpoint re-linearised the model"
    assert cycles[0]["operating_flows_m3s"] != switched[0]["operating_flows_m3s"]
    # that the figure is the work's own: the next test, whose work is made to take 60 ms


def test_work_between_cycles_that_passes_the_next_deadline_is_named_as_such(tmp_path):
    daemon = _relinearising_daemon(tmp_path)
    work = daemon.cycle.between_cycles  # what the runner calls after each cycle's record
    late_s = 1.5 * PERIOD_WALL_S

    def slow_once():  # a rebuild that takes longer than the period (a --speed far above this machine)
        work()
        if daemon.k == SLOW_CYCLE:
            time.sleep(late_s)

    daemon.cycle.between_cycles = slow_once
    _run(daemon)
    log = read_log(tmp_path / "run.mcap")
    cycles = {c["cycle"]: c for c in log["/qtsd/cycle"]}
    (alarm,) = _overrun_alarms(log, SLOW_CYCLE)
    assert "the controller's work after its write (a re-linearisation)" in alarm, alarm
    after = min(k for k in cycles if k > SLOW_CYCLE)
    assert cycles[after]["between_cycles_s"] >= late_s and cycles[after]["skipped_deadlines"] >= 1


def _stopped_in_commit(daemon: Daemon, stop_s: float) -> None:
    """Once started: cycle SLOW_CYCLE's commit stops this very process (a real SIGSTOP), and a helper
    process continues it ``stop_s`` after it saw it stopped (a real SIGCONT), as `kill -STOP` and `kill -CONT` would."""
    commit = daemon.recorder.commit

    def stopping_commit():
        commit()
        if daemon.k == SLOW_CYCLE:
            # the helper waits until this process is stopped before it counts stop_s: a start of the
            # helper that takes long (a fork of a large test process) must not eat into the stop
            pid = os.getpid()
            subprocess.Popen(["/bin/sh", "-c", f"until grep -q '^State:.*T' /proc/{pid}/status; do sleep 0.002; done;"
                                               f" sleep {stop_s}; kill -CONT {pid}"])
            os.kill(pid, signal.SIGSTOP)

    daemon.recorder.commit = stopping_commit


@pytest.mark.slow
@pytest.mark.parametrize("paced", [False, True])
def test_a_stop_while_a_cycle_is_recorded_is_named_as_a_stall_not_as_recording(tmp_path, paced):
    stop_s = 0.3
    daemon = _daemon(tmp_path, cycles=30, paced=paced)  # unpaced, the stop skips some 7 of them
    try:
        daemon.start()
        _stopped_in_commit(daemon, stop_s)
        daemon.run()
    finally:
        daemon.shutdown()
        daemon._journal_file.close()
    log = read_log(tmp_path / "run.mcap")
    (alarm,) = _overrun_alarms_after(log, SLOW_CYCLE)
    # before: "cycle 5 started 0.000 s late and took 0.001 s; recording it ended past the next deadline"
    assert "recording it" not in alarm and "the process was stopped or not scheduled for 0.3" in alarm, alarm
    (stall,) = events_of(log, "stall")
    data = stall["data"]
    assert data["wall_s"] >= stop_s and data["plant_s"] == pytest.approx(data["wall_s"] * SPEED)
    cycles = {c["cycle"]: c for c in log["/qtsd/cycle"]}
    if paced:  # the simulated plant waited at the next cycle's start: nothing skipped, nothing lost
        assert "no deadline skipped" in alarm and data["held_s"] >= data["plant_s"] - 2 * PERIOD_WALL_S * SPEED
        assert sorted(cycles) == list(range(len(cycles)))
        assert cycles[SLOW_CYCLE + 1]["t_s"] == (SLOW_CYCLE + 1) * 4.0
    else:  # the plant ran on: the deadlines the stop passed are skipped
        assert data["held_s"] == 0.0 and "deadline(s) skipped" in alarm
        after = min(k for k in cycles if k > SLOW_CYCLE)
        assert cycles[after]["skipped_deadlines"] >= int(stop_s / PERIOD_WALL_S) - 1


def _stopped_as_the_span_closes(daemon: Daemon, stop_s: float) -> None:
    """Once started: after cycle SLOW_CYCLE is recorded, the loop's next look for a SIGCONT stops this very
    process (a real SIGSTOP, continued ``stop_s`` later as in _stopped_in_commit). The loop looks at the
    checkpoint that closes the cycle's span, just after it read the wall: where issue 23's forked stall test
    was stopped when it logged a 10 s stop as a late start with no stall."""
    commit, poll = daemon.recorder.commit, daemon.runner.gauge.poll_continued
    armed = []

    def noting_commit():
        commit()
        if daemon.k == SLOW_CYCLE:
            armed.append(True)

    def stopping_poll():
        if armed:
            armed.clear()
            pid = os.getpid()
            subprocess.Popen(["/bin/sh", "-c", f"until grep -q '^State:.*T' /proc/{pid}/status; do sleep 0.002; done;"
                                               f" sleep {stop_s}; kill -CONT {pid}"])
            os.kill(pid, signal.SIGSTOP)
        return poll()  # the daemon's own read of its wakeup socket

    daemon.recorder.commit = noting_commit
    daemon.runner.gauge.poll_continued = stopping_poll


@pytest.mark.slow
def test_a_stop_just_after_the_loop_reads_the_wall_at_the_end_of_a_cycle_is_that_cycles_stall(tmp_path):
    stop_s = 0.3
    daemon = _daemon(tmp_path, cycles=30)
    try:
        daemon.start()
        _stopped_as_the_span_closes(daemon, stop_s)
        daemon.run()
    finally:
        daemon.shutdown()
        daemon._journal_file.close()
    log = read_log(tmp_path / "run.mcap")
    # before: no stall, and "cycle 6 started 0.309 s late (it took 0.002 s), so it ended past the next
    # deadline; 7 deadline(s) skipped"
    (stall,) = events_of(log, "stall")
    assert stall["data"]["wall_s"] >= stop_s and "(by the end of cycle 5)" in stall["detail"], stall["detail"]
    (alarm,) = _overrun_alarms_after(log, SLOW_CYCLE)
    assert "the process was stopped or not scheduled for 0.3" in alarm and "deadline(s) skipped" in alarm, alarm
    assert not [e for e in events_of(log, "alarm") if "started" in e["detail"] and "late" in e["detail"]]


def _overrun_alarms_after(log, k: int) -> list[str]:
    """The cycle_overrun alarms raised about cycle k (the alarm event is logged in the cycle after)."""
    return [e["detail"] for e in events_of(log, "alarm") if e["detail"].startswith("cycle_overrun")
            and f"cycle {k}" in e["detail"]]


def test_paced_a_read_that_hangs_for_periods_is_one_period_old_for_the_plant_and_not_a_stall(tmp_path):
    # The red team's "0.154 s stall before the write put the plant in the safe state" at speed 400:
    # here a read hangs 2.5 wall periods (10 s of plant time at this speed). The simulated plant
    # waits at the next cycle's start, so the command is at most a period old for it: the default
    # stall_s (one period) is not passed and the pumps get the controller's flows.
    hang_s = 2.5 * PERIOD_WALL_S
    _run(_daemon(tmp_path, hang_s=hang_s, paced=True))
    log = read_log(tmp_path / "run.mcap")
    cycles = {c["cycle"]: c for c in log["/qtsd/cycle"]}
    slow = cycles[SLOW_CYCLE]
    assert slow["read_s"] >= hang_s and slow["mode"] == "auto" and slow["fault"] is None, slow
    assert all(c["mode"] == "auto" for c in cycles.values())
    # the next cycle is the next period, and the plant's own clock (the truth logged with each cycle)
    # was then within that period: it never ran past the start of the cycle after the loop's
    assert sorted(cycles) == list(range(len(cycles)))  # no deadline skipped
    assert cycles[SLOW_CYCLE + 1]["t_s"] == (SLOW_CYCLE + 1) * 4.0
    truths = [p["t_s"] for p in log["/qtsd/sim/plant"]]
    assert all(c * 4.0 <= t < (c + 1) * 4.0 for c, t in zip(sorted(cycles), truths))


def test_paced_a_stall_s_shorter_than_the_period_still_writes_the_safe_state_when_the_plant_moved_that_far(tmp_path):
    from qtsd.config import parse_config

    data = load_config(None).model_dump()
    data["safety"]["stall_s"] = 1.0  # plant seconds, on the paced simulated plant
    hang_s = 2.5 * PERIOD_WALL_S  # the plant moves on until the next cycle's start: 4 s > 1 s
    _run(_daemon(tmp_path, hang_s=hang_s, config=parse_config(data), paced=True))
    slow = {c["cycle"]: c for c in read_log(tmp_path / "run.mcap")["/qtsd/cycle"]}[SLOW_CYCLE]
    assert slow["mode"] == "safe" and slow["fault"].endswith("s of plant time before its write (limit 1.000 s)")
    # how old the measurement was for the plant: more than the limit, and never more than the period
    assert 1.0 < float(slow["fault"].split()[2]) <= 4.0, slow["fault"]
