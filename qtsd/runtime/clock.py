"""The runner's clocks: where the k-th cycle starts, and how the runner gets there.

Both keep absolute deadlines: cycle k starts at t0 + k * period (no drift over
weeks). The virtual clock jumps to each deadline, so a dry run goes as fast as
the CPU allows. The monotonic clock waits for it on time.monotonic(), through
the ``wait`` callback of whoever runs it: the daemon serves its control socket
there. The plant's time is ``speed`` times the wall time since the start.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass


@dataclass(frozen=True)
class Start:
    t_s: float  # the cycle's time in plant seconds since the run started
    start_error_s: float  # how late (+) the cycle started against its deadline, in wall seconds


class VirtualClock:
    """Plant time that moves only when the runner moves it: the k-th cycle is at k * period_s.

    Callable (the simulated driver reads the plant time from it); ``t_s`` may also be set by hand.
    """

    realtime = False

    def __init__(self, period_s: float | None = None):
        self.period_s = period_s
        self.t_s = 0.0

    def __call__(self) -> float:
        return self.t_s

    def plant_time_s(self) -> float:
        return self.t_s

    def start(self) -> None:
        self.t_s = 0.0

    def begin(self, k: int) -> Start:
        self.t_s = k * self.period_s
        return Start(self.t_s, 0.0)

    def timing(self, k: int, started: Start) -> dict | None:
        return None  # a virtual cycle takes no time: its record has no timing

    def missed_after(self, k: int) -> int:
        return 0


def sleep_until(deadline: float, monotonic=time.monotonic) -> None:
    remaining = deadline - monotonic()
    if remaining > 0:
        time.sleep(remaining)


class MonotonicClock:
    """Absolute deadlines on the monotonic clock, ``speed`` plant seconds per wall second."""

    realtime = True

    def __init__(self, period_s: float, speed: float = 1.0, wait=None, monotonic=time.monotonic):
        self.period_s = period_s
        self.speed = speed
        self.period_wall_s = period_s / speed
        self.monotonic = monotonic
        self._wait = wait or (lambda deadline: sleep_until(deadline, monotonic))
        self.t0: float | None = None
        self._started_wall = 0.0

    def __call__(self) -> float:
        return self.plant_time_s()

    def plant_time_s(self) -> float:
        """Plant seconds since the start (0 before it)."""
        return 0.0 if self.t0 is None else (self.monotonic() - self.t0) * self.speed

    def start(self) -> None:
        self.t0 = self.monotonic()

    def deadline(self, k: int) -> float:
        return self.t0 + k * self.period_wall_s

    def begin(self, k: int) -> Start:
        """Wait for cycle k's deadline (through ``wait``), then say when the cycle started."""
        deadline = self.deadline(k)
        self._wait(deadline)
        started = self._started_wall = self.monotonic()
        return Start((started - self.t0) * self.speed, started - deadline)

    def timing(self, k: int, started: Start) -> dict:
        ended = self.monotonic()
        # overrun: this cycle ended after the next one's deadline (it started late, or took long)
        return {"start_error_s": started.start_error_s, "cycle_s": ended - self._started_wall,
                "overrun": ended >= self.deadline(k + 1)}

    def missed_after(self, k: int) -> int:
        """How many deadlines after cycle k have already passed: skipped, never caught up."""
        now = self.monotonic()
        next_deadline = self.deadline(k + 1)
        if next_deadline > now:
            return 0
        return math.floor((now - next_deadline) / self.period_wall_s) + 1
