"""A stop of the process wherever it lands in the loop is one stall, with its span and its SIGCONT.

The real runner, control cycle, safety layer, controller and simulated plant on the monotonic clock at
speed 1 (the plant follows the wall, as on the rig), whose wall moves by hand: waiting moves it to the
deadline, and the process is stopped once, for 10 s, at one point of the loop's work, a reading of the
wall or a wait for a deadline. Continued, its SIGCONT's byte waits on the daemon's wakeup socket until the
loop reads it: in the wait for the next deadline (the daemon's select) or at a checkpoint (the poll).
Each test stops it at every such point of the first cycles in turn.
"""

from __future__ import annotations

import pytest

from drivers import make_driver
from qtsd.config import parse_config
from qtsd.control import build_controller
from qtsd.runtime.clock import MonotonicClock
from qtsd.runtime.runner import dry_runner
from qtsd.scenario import parse_scenario

PERIOD_S = 4.0
STOP_S = 10.0  # longer than two periods: deadlines are skipped whatever the stop's place
CYCLES = 9  # the cycle numbers run to (skipped ones count)
START = [0.1211, 0.0935, 0.0899, 0.0675]  # eq. (5) at the operating flows (ERRATA.md)


class Wall:
    """The monotonic clock; the process is stopped for STOP_S at point ``stop_at`` (None: never) of the
    loop, counting each reading of the clock and each wait for a deadline."""

    def __init__(self, stop_at: int | None):
        self.now = 1000.0
        self.stop_at, self.points, self.byte = stop_at, 0, False
        self.drain = None  # the daemon's select: it reads the wakeup socket and tells the gauge
        self.started = 0  # the point that read plant time 0

    def _point(self) -> bool:
        self.points += 1
        return self.points == self.stop_at

    def __call__(self) -> float:
        now = self.now
        if self._point():  # stopped right after this reading
            self.now += STOP_S
            self.byte = True
        return now

    def wait(self, deadline: float) -> None:
        if self._point() and deadline > self.now:  # stopped half-way through the sleep: its byte wakes the select
            self.now = (self.now + deadline) / 2 + STOP_S
            self.byte = False
            self.drain()
        elif self.points == self.stop_at:  # no sleep: stopped as the wait began
            self.now += STOP_S
            self.byte = True
        self.now = max(self.now, deadline)

    def poll(self) -> bool:
        """The daemon's read of its wakeup socket at a checkpoint: whether a SIGCONT's byte was there."""
        was, self.byte = self.byte, False
        return was


class Events:
    """The run's log of events (only those are read here)."""

    def __init__(self):
        self.events = []

    def write(self, topic, t_s, message) -> None:
        pass

    def event(self, t_s, kind, detail, data=None) -> None:
        self.events.append((kind, detail, data))

    def commit(self) -> None:
        pass


def _run(stop_at: int | None) -> tuple[Wall, list]:
    config = parse_config({})
    scenario = parse_scenario({"duration_s": 1000.0, "plant": {"initial_levels_m": START, "sensor_noise_std_m": 0.0}})
    wall = Wall(stop_at)
    clock = MonotonicClock(PERIOD_S, 1.0, wait=wall.wait, monotonic=wall)
    controller = build_controller(config)
    driver = make_driver(config, scenario, clock, kind="sim")
    driver.open()
    log = Events()
    runner = dry_runner(config, driver, controller, clock, log, scenario, setpoint_m=(0.0935, 0.0675))
    runner.gauge.poll_continued = wall.poll
    wall.drain = runner.gauge.continued
    runner.start()  # as the daemon starts it, just before READY
    wall.started = wall.points  # the last of them read plant time 0
    runner.run(CYCLES)
    runner.gauge.close()
    driver.close()
    return wall, log.events


def _points_of_the_first_cycles() -> range:
    """Every point from plant time 0 (the clock's start) to the end of the fourth cycle: a stop there is
    judged, and its alarm logged, before the run ends."""
    wall, events = _run(None)
    assert not [e for e in events if e[0] in ("stall", "alarm")]  # unstopped: no stall and no overrun
    per_cycle = (wall.points - wall.started) / CYCLES
    return range(wall.started, wall.started + int(4 * per_cycle) + 1)


@pytest.mark.parametrize("stop_at", _points_of_the_first_cycles())
def test_a_stop_at_any_point_of_the_cycle_or_of_its_wait_is_one_stall_and_the_overrun_names_it(stop_at):
    wall, events = _run(stop_at)
    assert wall.points >= stop_at  # it was stopped
    stalls = [(detail, data) for kind, detail, data in events if kind == "stall"]
    assert len(stalls) == 1, (stop_at, events)
    detail, data = stalls[0]
    # all of the stop, less the sleep it may have taken the place of (at most a period): 6 s or more
    assert STOP_S - PERIOD_S <= data["wall_s"] <= STOP_S + 0.05, (stop_at, detail)
    assert data["held_s"] == 0.0 and data["plant_s"] == data["wall_s"]
    # the deadlines it passed are skipped, and the overrun says it was the stall, not a late start
    overruns = [detail for kind, detail, _ in events if kind == "alarm" and detail.startswith("cycle_overrun")
                and "deadline(s) skipped" in detail]
    assert overruns and all("the process was stopped or not scheduled for" in a for a in overruns), (stop_at, overruns)
