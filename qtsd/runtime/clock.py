"""The runner's clocks: where the k-th cycle starts, and how the runner gets there.

Both keep absolute deadlines: cycle k starts at t0 + k * period (no drift over
weeks; paced, below, is the exception). The virtual clock jumps to each deadline, so a dry run goes as fast as
the CPU allows. The monotonic clock waits for it on time.monotonic(), through
the ``wait`` callback of whoever runs it: the daemon serves its control socket
there. The plant's time is ``speed`` times the wall time since the start.

Paced (the simulated plant at ``--speed`` above 1): the plant's time still runs
at ``speed`` times the wall clock, but never past the start of the loop's next
cycle. A loop that loses the CPU (SIGSTOP, a busy machine) finds the plant
waiting where it left it: the plant advances at most one period per cycle,
as in a dry run, and no deadline is skipped. Each cycle starts at k * period
of plant time and is due one wall period after the last one started. The
plant seconds it waited are counted (``plant_held_s``). A real plant, or the
simulated one at speed 1, does not wait: there a stall is a real fault.

``LoopGauge`` tells, between two checkpoints of the loop, how long its thread
was not running: stopped (SIGSTOP; the OS shell notes each SIGCONT), or
runnable and waiting for a CPU (the kernel's run-queue delay).
"""

from __future__ import annotations

import math
import os
import time
from dataclasses import dataclass


@dataclass(frozen=True)
class Start:
    """When a cycle starts: its plant time, and how late it is on the wall."""

    t_s: float  # the cycle's time in plant seconds since the run started
    start_error_s: float  # how late (+) the cycle started against its deadline, in wall seconds
    started_wall: float = 0.0  # when it started, on the monotonic clock (a virtual cycle: 0)


class VirtualClock:
    """Plant time that moves only when the runner moves it: the k-th cycle is at k * period_s.

    Callable (the simulated driver reads the plant time from it); ``t_s`` may also be set by hand.
    """

    realtime = False
    paced = False

    def __init__(self, period_s: float | None = None):
        self.period_s = period_s
        self.t_s = 0.0

    def __call__(self) -> float:
        return self.t_s

    def plant_time_s(self) -> float:
        """The plant time the runner last moved to."""
        return self.t_s

    def start(self) -> None:
        """Back to plant time 0."""
        self.t_s = 0.0

    def begin(self, k: int) -> Start:
        """Jump to cycle k's time, k * period_s: never late."""
        self.t_s = k * self.period_s
        return Start(self.t_s, 0.0)

    def timing(self, k: int, started: Start) -> dict | None:
        """None: a virtual cycle takes no time, so its record has no timing."""
        return None

    def missed_after(self, k: int, now: float | None = None) -> int:
        """0: a virtual clock skips no deadline."""
        return 0

    def plant_held_s(self, now: float | None = None) -> float:
        """0: the virtual plant never waits for the loop."""
        return 0.0


def sleep_until(deadline: float, monotonic=time.monotonic) -> None:
    """Sleep until ``deadline`` on ``monotonic`` (at once if it has passed)."""
    remaining = deadline - monotonic()
    if remaining > 0:
        time.sleep(remaining)


class MonotonicClock:
    """Absolute deadlines on the monotonic clock, ``speed`` plant seconds per wall second.

    ``paced``: the simulated plant waits for the loop (see the module's docstring).
    """

    realtime = True

    def __init__(self, period_s: float, speed: float = 1.0, wait=None, monotonic=time.monotonic,
                 paced: bool = False):
        self.period_s = period_s
        self.speed = speed
        self.period_wall_s = period_s / speed
        self.monotonic = monotonic
        self.paced = paced
        self._wait = wait or (lambda deadline: sleep_until(deadline, monotonic))
        self.t0: float | None = None
        self._started_wall = 0.0
        # paced: the plant was at _anchor_s at wall time _anchor_wall, and stops at _ceiling_s
        self._anchor_s = self._anchor_wall = 0.0
        self._ceiling_s = 0.0

    def __call__(self) -> float:
        return self.plant_time_s()

    def plant_time_s(self) -> float:
        """Plant seconds since the start (0 before it)."""
        if self.t0 is None:
            return 0.0
        if self.paced:
            return min(self._anchor_s + (self.monotonic() - self._anchor_wall) * self.speed, self._ceiling_s)
        return (self.monotonic() - self.t0) * self.speed

    def plant_held_s(self, now: float | None = None) -> float:
        """Plant seconds the paced plant has waited for the loop since the start, until ``now``
        (monotonic; default: now). 0 unpaced."""
        if self.t0 is None or not self.paced:
            return 0.0
        now = self.monotonic() if now is None else now
        plant_s = min(self._anchor_s + (now - self._anchor_wall) * self.speed, self._ceiling_s)
        return (now - self.t0) * self.speed - plant_s

    def start(self) -> None:
        """Plant time 0 is now; cycle 0 is due now."""
        self.t0 = self._anchor_wall = self.monotonic()
        self._anchor_s, self._ceiling_s = 0.0, self.period_s

    def deadline(self, k: int) -> float:
        """When cycle k is due, on the monotonic clock."""
        if self.paced:  # when the plant reaches cycle k's time, k * period, at the speed
            return self._anchor_wall + (k * self.period_s - self._anchor_s) / self.speed
        return self.t0 + k * self.period_wall_s

    def begin(self, k: int) -> Start:
        """Wait for cycle k's deadline (through ``wait``), then say when the cycle started."""
        deadline = self.deadline(k)
        self._wait(deadline)
        started = self._started_wall = self.monotonic()
        if self.paced:  # the plant waited at k * period for the loop; it runs on from there
            t_s = k * self.period_s
            self._anchor_s, self._anchor_wall, self._ceiling_s = t_s, started, t_s + self.period_s
            return Start(t_s, started - deadline, started)
        return Start((started - self.t0) * self.speed, started - deadline, started)

    def timing(self, k: int, started: Start) -> dict:
        """The record's timing fields of cycle k: how late it started, how long it took, whether it overran."""
        ended = self.monotonic()
        # overrun: this cycle ended after the next one's deadline (it started late, or took long)
        return {"start_error_s": started.start_error_s, "cycle_s": ended - self._started_wall,
                "overrun": ended >= self.deadline(k + 1)}

    def missed_after(self, k: int, now: float | None = None) -> int:
        """How many deadlines after cycle k have passed by ``now`` (default: now): skipped, never caught
        up. Paced, none: the plant waits for the next cycle instead."""
        if self.paced:
            return 0
        now = self.monotonic() if now is None else now
        next_deadline = self.deadline(k + 1)
        if next_deadline > now:
            return 0
        return math.floor((now - next_deadline) / self.period_wall_s) + 1


@dataclass(frozen=True)
class Checkpoint:
    """One moment of the loop, as the gauge compares two of them."""

    wall_s: float  # monotonic
    cpu_s: float  # the loop thread's CPU time
    runqueue_s: float  # the loop thread's time runnable but waiting for a CPU
    held_s: float  # plant seconds the paced plant has waited in total
    continues: int = 0  # SIGCONTs the OS shell had noted by then, in total


class LoopGauge:
    """How long the loop's thread was not running between two of its checkpoints.

    Not running is off the CPU where the loop meant to run: stopped (SIGSTOP,
    a debugger, Ctrl-Z), or runnable and waiting for a CPU. The kernel counts
    the second per thread (/proc/thread-self/schedstat, its second field:
    run-queue delay in ns; Documentation/scheduler/sched-stats.rst). A stop it
    does not count; the continue is a signal, SIGCONT, which the OS shell
    notes in ``continued`` (read while the loop waits for a deadline), and
    which ``poll_continued`` (the OS shell's, if set) is asked about at each
    checkpoint. A span with a continue in it was stopped for its off-CPU time,
    less the sleep the loop meant to take (its wait for the deadline). Blocking
    I/O (a DAQ read, an fsync) is neither, and a span with no continue and no
    run-queue delay was not stalled.

    Why a poll: CPython 3.11 may run a Python signal handler late, after the
    loop's next checkpoint, when another thread (the journal's) runs Python
    code; the signal's byte on the wakeup fd (signal.set_wakeup_fd) is written
    when the signal arrives, so the daemon reads that instead. Linux gives a
    SIGCONT sent to the process to the thread its pid names first, the main
    thread, the loop's (kernel/signal.c, complete_signal), and a stopped thread
    runs the handler, which writes the byte, before its own code: so a byte not
    there when the loop asks is of a stop after it asked.
    """

    SCHEDSTAT = "/proc/thread-self/schedstat"

    def __init__(self, clock):
        self.clock = clock
        self._fd: int | None = None
        self._opened = False
        self._continues = 0  # SIGCONTs noted so far
        self.poll_continued = None  # the OS shell's: () -> bool, whether a SIGCONT came since it was last asked

    def continued(self) -> None:
        """A SIGCONT came: the process was stopped until then, within the span being run."""
        self._continues += 1

    def _poll(self) -> bool:
        poll = self.poll_continued
        if poll is not None and poll():
            self._continues += 1
            return True
        return False

    def _runqueue_s(self) -> float:
        if not self._opened:  # opened by the loop's own thread: thread-self is the thread that opens it
            self._opened = True
            try:
                self._fd = os.open(self.SCHEDSTAT, os.O_RDONLY)
            except OSError:
                self._fd = None
        if self._fd is None:
            return 0.0
        try:
            return int(os.pread(self._fd, 96, 0).split()[1]) * 1e-9
        except (OSError, IndexError, ValueError):
            return 0.0

    def checkpoint(self) -> Checkpoint:
        """The loop's wall, CPU and run-queue times now, what the paced plant has waited, and the
        SIGCONTs so far."""
        # A stop and its SIGCONT must fall into the same span. A stop before this reading of the wall
        # has its SIGCONT's byte waiting by the poll after it; a byte found there may also be of a stop
        # between the two, so the wall is read again, after it. The first poll that finds nothing
        # closes the span: a stop after it is the next span's, and so is its SIGCONT. (CPU time and
        # run-queue delay do not grow while stopped.)
        while True:
            now = self.clock.monotonic()
            point = Checkpoint(now, time.thread_time(), self._runqueue_s(), self.clock.plant_held_s(now),
                               self._continues)
            if not self._poll():
                return point

    def not_running_s(self, before: Checkpoint, after: Checkpoint, asleep_s: float) -> float:
        """Wall seconds the loop was not running between ``before`` and ``after``, of which it
        meant to sleep ``asleep_s``."""
        # off the CPU while due to run: the most that can have been a stall
        due_off_cpu_s = max(0.0, (after.wall_s - before.wall_s) - (after.cpu_s - before.cpu_s) - asleep_s)
        if after.continues > before.continues:  # stopped within the span
            return due_off_cpu_s
        # a wait for a CPU within the planned sleep (woken early to serve the socket) delayed nothing
        return min(max(0.0, after.runqueue_s - before.runqueue_s), due_off_cpu_s)

    def close(self) -> None:
        """Close the schedstat file."""
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None
