"""The runner's clocks on a hand-moved monotonic clock: where the plant's time goes when the loop stalls.

Real time (speed 1, or a real plant): the plant's time is the wall's, a stall is
time the plant ran on, and the deadlines it passed are skipped. Paced (the
simulated plant at --speed above 1): the plant never runs past the loop's next
cycle, so a stall costs the rehearsal wall time, not plant time at full flow.
"""

from __future__ import annotations

import pytest

from qtsd.runtime.clock import Checkpoint, LoopGauge, MonotonicClock

PERIOD_S = 4.0


class Wall:
    """A monotonic clock that moves when the test says; waiting for a deadline moves it there."""

    def __init__(self):
        self.now = 100.0

    def __call__(self) -> float:
        return self.now

    def wait(self, deadline: float) -> None:
        self.now = max(self.now, deadline)


def _clock(speed: float, paced: bool) -> tuple[MonotonicClock, Wall]:
    wall = Wall()
    clock = MonotonicClock(PERIOD_S, speed, wait=wall.wait, monotonic=wall, paced=paced)
    clock.start()
    return clock, wall


def test_paced_a_stall_of_the_loop_leaves_the_plant_at_the_next_cycle_and_skips_no_deadline():
    clock, wall = _clock(400.0, paced=True)
    period_wall_s = PERIOD_S / 400.0
    assert clock.begin(0).t_s == 0.0
    wall.now += 0.001  # the cycle's work: 0.4 s of plant time
    assert clock.plant_time_s() == pytest.approx(0.4)
    wall.now += 0.5  # SIGSTOP for 0.5 s: 200 s of plant time on the wall
    assert clock.plant_time_s() == PERIOD_S  # the plant waits at the next cycle's start
    assert clock.missed_after(0) == 0
    start = clock.begin(1)
    assert start.t_s == PERIOD_S and start.start_error_s == pytest.approx(0.501 - period_wall_s)
    assert clock.plant_held_s() == pytest.approx(0.501 * 400 - PERIOD_S)
    # from there the plant runs at the speed again, and the next cycle is due one wall period on
    assert clock.deadline(2) == pytest.approx(wall.now + period_wall_s)
    wall.now += period_wall_s / 2
    assert clock.plant_time_s() == pytest.approx(PERIOD_S * 1.5)
    assert clock.begin(2).t_s == 2 * PERIOD_S and clock.begin(3).start_error_s == pytest.approx(0.0)


def test_paced_the_plant_moves_at_most_one_period_while_a_cycle_stalls_before_its_write():
    clock, wall = _clock(400.0, paced=True)
    clock.begin(0)
    start = clock.begin(1)
    read_s = clock.plant_time_s()
    wall.now += 0.154  # the red team's stall before a write: 61.6 s of plant time on the wall at this speed
    assert clock.plant_time_s() - read_s == pytest.approx(PERIOD_S)
    assert clock.timing(1, start)["overrun"] is True  # the record still says the cycle overran


def test_real_time_a_stall_is_plant_time_that_ran_on_and_its_deadlines_are_skipped():
    clock, wall = _clock(1.0, paced=False)
    clock.begin(0)
    wall.now += 10.0  # the process stopped for 10 s: the real plant ran on
    assert clock.plant_time_s() == pytest.approx(10.0)
    assert clock.missed_after(0) == 2  # deadlines at 4 s and 8 s passed: skipped, never caught up
    start = clock.begin(3)
    assert start.t_s == pytest.approx(12.0) and clock.plant_held_s() == 0.0


def test_unpaced_at_a_speed_the_plant_follows_the_wall_clock_times_the_speed():
    clock, wall = _clock(400.0, paced=False)  # a hardware driver against `qtsd plant --speed 400`
    clock.begin(0)
    wall.now += 0.5005
    assert clock.plant_time_s() == pytest.approx(200.2) and clock.missed_after(0) == 50


def _point(wall_s, cpu_s=0.0, runqueue_s=0.0, continues=0) -> Checkpoint:
    return Checkpoint(wall_s, cpu_s, runqueue_s, 0.0, continues)


def test_the_gauge_counts_a_stop_only_when_a_sigcont_came_and_not_the_sleep_the_loop_meant_to_take():
    gauge = LoopGauge(MonotonicClock(PERIOD_S))
    before, after = _point(100.0, cpu_s=1.0), _point(105.01, cpu_s=1.002)
    # off the CPU for 5.008 s, of which it meant to sleep 4 s (its wait for the deadline); no SIGCONT:
    # that was blocking I/O (a DAQ read, an fsync), not a stall
    assert gauge.not_running_s(before, after, asleep_s=4.0) == 0.0
    continued = _point(105.01, cpu_s=1.002, continues=1)  # a SIGCONT noted within the span
    assert gauge.not_running_s(before, continued, asleep_s=4.0) == pytest.approx(1.008)
    # a continue belongs to the span it came in, not to the next
    assert gauge.not_running_s(continued, _point(107.0, continues=1), asleep_s=0.0) == 0.0


class StoppedOnce(Wall):
    """A monotonic clock whose process is stopped for ``stop_s`` right after its reading number ``at``
    (SIGSTOP), then continued: the SIGCONT's byte waits for the OS shell to read it (``poll``)."""

    def __init__(self, at: int, stop_s: float):
        super().__init__()
        self.at, self.stop_s, self.readings, self.byte = at, stop_s, 0, False

    def __call__(self) -> float:
        self.readings += 1
        now = self.now
        if self.readings == self.at:
            self.now += self.stop_s
            self.byte = True
        return now

    def poll(self) -> bool:
        """The daemon's read of its wakeup socket: whether a SIGCONT's byte was there."""
        was, self.byte = self.byte, False
        return was


def test_a_sigcont_noted_in_the_wait_or_waiting_at_a_checkpoint_is_counted_by_that_checkpoint():
    wall = Wall()
    gauge = LoopGauge(MonotonicClock(PERIOD_S, monotonic=wall))
    first = gauge.checkpoint()
    gauge.continued()  # the OS shell read a SIGCONT's byte while the loop waited for its deadline
    second = gauge.checkpoint()
    # a byte not read yet (the stop was in the last stretch of the sleep, or in the cycle): the
    # checkpoint asks the OS shell
    gauge.poll_continued = iter([True, False]).__next__
    third = gauge.checkpoint()
    assert (first.continues, second.continues, third.continues) == (0, 1, 2)


def test_a_stop_right_after_a_checkpoint_reads_the_wall_is_in_the_span_that_checkpoint_ends_with_its_sigcont():
    # Issue 23's forked stall test: the SIGSTOP landed between the checkpoint's reading of the wall and
    # its look for a SIGCONT; the loop gave the continue to the span before (no stop in it) and the
    # 10 s to the next (no continue in it): no stall, only "cycle 1 started 6.011 s late".
    wall = StoppedOnce(at=2, stop_s=10.0)
    gauge = LoopGauge(MonotonicClock(PERIOD_S, monotonic=wall))
    gauge.poll_continued = wall.poll
    before = gauge.checkpoint()
    after = gauge.checkpoint()  # stopped right after its reading of the wall
    later = gauge.checkpoint()
    assert after.wall_s == 110.0 and after.continues == 1
    assert gauge.not_running_s(before, after, asleep_s=0.0) == pytest.approx(10.0, abs=0.01)
    assert gauge.not_running_s(after, later, asleep_s=0.0) == 0.0


def test_the_gauge_counts_the_run_queue_delay_as_not_scheduled():
    gauge = LoopGauge(MonotonicClock(PERIOD_S))
    assert gauge.not_running_s(_point(0.0, runqueue_s=3.0), _point(1.0, runqueue_s=3.25), asleep_s=0.0) == 0.25
    # but not a wait for a CPU inside the sleep it meant to take (woken early to serve the socket):
    # the loop was 2 ms past its deadline, and no more can have been lost
    late = _point(4.003, cpu_s=0.001, runqueue_s=0.5)
    assert gauge.not_running_s(_point(0.0), late, asleep_s=4.0) == pytest.approx(0.002)


def test_the_gauge_reads_the_kernels_run_queue_delay_of_this_thread():
    gauge = LoopGauge(MonotonicClock(PERIOD_S))
    first = gauge.checkpoint()
    second = gauge.checkpoint()
    gauge.close()
    # /proc/thread-self/schedstat: "on-CPU ns, run-queue ns, timeslices" (sched-stats.rst, version 15)
    with open("/proc/thread-self/schedstat") as f:
        fields = f.read().split()
    assert len(fields) == 3 and 0.0 <= first.runqueue_s <= second.runqueue_s <= int(fields[1]) * 1e-9
    assert first.wall_s <= second.wall_s and first.cpu_s <= second.cpu_s
