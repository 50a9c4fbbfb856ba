"""The one loop: the daemon, the dry run and the rehearsals are this, with other clocks and drivers.

Per cycle, in this order: the operator moves on (an experiment's next step),
the scenario's events that are due are logged, the cycle's three phases run
(qtsd.runtime.cycle: read, update, write; the write's record takes the
runner's timing fields), the record and the plant's
truth (``driver.plant_truth()``: the simulated plant's, None for a real DAQ)
are written, the log is committed per the policy, and the observers are told
(the dry run's summary; the daemon's status, watchdog and recorder alarm).
Last, the controller's work that can wait until the outputs are written
(``ControlCycle.between_cycles``: a re-linearisation's rebuild) runs, off the
read-to-write path; its wall time goes into the next record. A driver that
fails is closed and reopened with a back-off when the runner has a
``reconnect`` policy (the daemon); a dry run keeps its driver open.
"""

from __future__ import annotations

import time
from typing import Callable

from drivers import Driver, DriverError

from qtsd.runtime import events
from qtsd.config import Config
from qtsd.runtime.cycle import ControlCycle
from qtsd.runtime.clock import LoopGauge, Start, VirtualClock
from qtsd.runtime.operator import Operator
from qtsd.runtime.protocols import Clock, Controller, Recorder
from qtsd.runtime.reconnect import Reconnect

# A dry run commits its log every 75 cycles (5 min of plant time at 4 s), not every cycle as the
# daemon does: a dry run can be run again from its scenario and seed, so a crash loses nothing
# that cannot be had back, and larger chunks compress to half the size at less cost per cycle.
DRY_RUN_COMMIT_CYCLES = 75

Observer = Callable[["Runner", float, dict, "dict | None"], None]  # (runner, t_s, record, truth)


class NoRecorder:
    """A run without a log."""

    fault: str | None = None

    def write(self, topic: str, t_s: float, message: dict) -> None:
        """Nothing is kept."""

    def event(self, t_s: float, kind: str, detail: str, data: dict | None = None) -> None:
        """Nothing is kept."""

    def commit(self) -> None:
        """Nothing to commit."""

    def close(self, wait_s: float = 0.0) -> None:
        """Nothing to close."""


class Runner:
    """The one loop over an injected clock: the daemon's, a dry run's, a rehearsal's (see the module)."""

    def __init__(self, config: Config, driver: Driver, cycle: ControlCycle, clock: Clock,
                 operator: Operator, emit, *, recorder: Recorder | None = None, scenario=None, commit_every: int = 1,
                 reconnect: Reconnect | None = None, observers: tuple[Observer, ...] = (),
                 stall_s: float | None = None, stall_clock: Callable[[], float] | None = None):
        self.config = config
        self.driver = driver
        self.cycle = cycle
        self.safety = cycle.safety
        self.clock = clock
        self.operator = operator
        self.emit = emit  # emit(kind, detail, t_s=None, data=None): the log, and the journal for the daemon
        self.recorder: Recorder = recorder or NoRecorder()
        self.commit_every = commit_every
        self.reconnect = reconnect
        self.observers = observers
        self.stall_s = stall_s
        self.stall_clock = stall_clock  # what stall_s is judged on: None, the wall clock
        self._pending = sorted(scenario.event, key=lambda e: e.at_s) if scenario is not None else []
        self.stopping = False
        self.k = 0
        self.t_s = 0.0
        self.deadlines_skipped = 0  # in total; a record's skipped_deadlines: just before its cycle
        self._skipped_before_next = 0
        self._between_cycles_s = 0.0  # wall time of the controller's work after the last cycle
        self.last_record: dict | None = None
        self.last_timing = {"start_error_s": 0.0, "cycle_s": 0.0, "overrun": False}
        self._start = Start(0.0, 0.0)  # the cycle being run
        # on the monotonic clock: how long the loop was not running (stopped, not scheduled) between cycles
        self.gauge = LoopGauge(clock) if clock.realtime else None
        self._first_mark = None  # where the loop's first span began, when start() began it

    def start(self) -> None:
        """Plant time 0 is now (the clock starts), and so is the loop's first span: a stop between this
        and the first cycle is that cycle's stall, not only its late start."""
        self._first_mark = self.gauge.checkpoint() if self.gauge is not None else None
        self.clock.start()

    def run(self, cycles: int | None = None) -> None:
        """Cycles until ``stopping`` (a signal) or until cycle number ``cycles`` (skipped ones count)."""
        gauge = self.gauge
        mark, self._first_mark = self._first_mark, None
        if mark is None and gauge is not None:
            mark = gauge.checkpoint()
        while not self.stopping:
            start = self.clock.begin(self.k)
            if self.stopping:
                break
            self.one_cycle(start)
            k = self.k
            # the deadlines skipped are those passed by the checkpoint that closes the cycle's span: a stop
            # before it is judged with them, one after it with the next cycle's
            now = gauge.checkpoint() if gauge is not None else None
            missed = self.clock.missed_after(k, now.wall_s if now is not None else None)
            self.k += 1 + missed
            if missed:
                self.deadlines_skipped += missed
                self._skipped_before_next = missed
            if gauge is None:  # a virtual clock: no cycle is ever late
                self.safety.set_alarm("cycle_overrun", False, "")
            else:
                self._judge_timing(k, start, missed, mark, now)
                mark = now
            if cycles is not None and self.k >= cycles:
                break

    def _judge_timing(self, k: int, start, missed: int, before, after) -> None:
        """After cycle k's work: log a stall of the process, and raise ``cycle_overrun`` when the loop
        was late (skipped deadlines; paced, the simulated plant waited a period or more) and say why."""
        clock = self.clock
        deadline = start.started_wall - start.start_error_s
        stalled_s = self.gauge.not_running_s(before, after, asleep_s=max(0.0, deadline - before.wall_s))
        held_s = after.held_s - before.held_s  # plant seconds the paced plant waited for the loop
        stall = None
        if stalled_s >= clock.period_wall_s:  # the loop lost the CPU for a period or more
            stall = self._stall(k, stalled_s, held_s)
        if clock.paced:
            behind_s, late = held_s / clock.speed, held_s >= clock.period_s
        else:
            behind_s, late = after.wall_s - clock.deadline(k + 1), missed > 0
        if not late:
            self.safety.set_alarm("cycle_overrun", False, "")
            return
        cause = stall if stall is not None and stalled_s >= behind_s / 2 else self._overrun_cause(k, start, after.wall_s)
        outcome = (f"the simulated plant waited {held_s:.4g} s of plant time for the loop, no deadline skipped"
                   if clock.paced else f"{missed} deadline(s) skipped")
        self.safety.set_alarm("cycle_overrun", True, f"{cause}; {outcome}")
        self.last_timing["overrun"] = True

    def _stall(self, k: int, stalled_s: float, held_s: float) -> str:
        """The event ``stall``, with its length in wall and plant seconds; returns its sentence."""
        clock = self.clock
        plant_s = stalled_s * clock.speed
        said = (f"the process was stopped or not scheduled for {stalled_s:.3f} s when the loop was due to run "
                f"(by the end of cycle {k})")
        if clock.paced:
            then = (f" ({plant_s:.4g} s of plant time at speed {clock.speed:g}); the simulated plant waited "
                    f"{held_s:.4g} s for the loop instead of running on")
        else:
            then = f"; the plant ran on without the loop for {plant_s:.4g} s of plant time"
        self.emit("stall", said + then, self.t_s, data={"wall_s": stalled_s, "plant_s": plant_s, "held_s": held_s})
        return said

    def one_cycle(self, start: Start) -> None:
        """One cycle at ``start``: the operator and the scenario move on, then read -> update -> write, then
        the record and the plant's truth go to the log, the observers are told, and the deferred work runs."""
        t_s = self.t_s = start.t_s
        self.operator.advance(t_s)
        while self._pending and self._pending[0].at_s <= t_s:
            e = self._pending.pop(0)
            sentence, data = events.scenario_event(e)
            self.emit(e.kind, sentence, e.at_s, data=data)
        rc = self.reconnect
        if rc is not None and rc.due(t_s):
            self._reopen(t_s)
        setpoint_m, mode, manual_flows_m3s = self.operator.command()
        truth = self.driver.plant_truth()  # the truth at the moment of the measurement
        cycle, self._start = self.cycle, start
        reading = cycle.read(t_s, self.stall_clock)
        decided = cycle.update(reading, setpoint_m, mode, manual_flows_m3s)
        # a virtual clock's cycle takes no time (VirtualClock.timing is None): no timing to ask it for
        outcome = cycle.write(decided, self.stall_s, self.stall_clock, self._timing if self.gauge is not None else None)
        if rc is not None:
            if outcome.driver_failed and rc.open:
                self._close_driver(t_s, outcome.fault)
            elif not outcome.driver_failed:
                rc.healthy()
        self._skipped_before_next = 0
        record = self.last_record = outcome.record
        for e in outcome.events:
            self.emit(*e, t_s, data=getattr(e, "data", None))
        self.recorder.write("/qtsd/cycle", t_s, record)
        if truth is not None:
            self.recorder.write("/qtsd/sim/plant", t_s, truth)
        if (self.k + 1) % self.commit_every == 0:
            self.recorder.commit()  # after the outputs: a SIGKILL from here on loses nothing of this cycle
        for observe in self.observers:
            observe(self, t_s, record, truth)
        started = time.perf_counter()
        self.cycle.between_cycles()
        self._between_cycles_s = time.perf_counter() - started

    def _timing(self) -> dict | None:
        """The record's timing fields of the cycle being written (None on a virtual clock): the clock's,
        the cycle number, the deadlines skipped just before it and the deferred work after the last one."""
        timing = self.clock.timing(self.k, self._start)
        if timing is None:
            return None
        self.last_timing = timing
        return {**timing, "cycle": self.k, "skipped_deadlines": self._skipped_before_next,
                "between_cycles_s": self._between_cycles_s}

    def _overrun_cause(self, k: int, start, now_wall: float) -> str:
        """Why cycle k ended past the next deadline: a long cycle, a late start (the machine, a serve turn),
        the controller's work after the write (a re-linearisation), or recording it."""
        t = self.last_timing
        period_wall_s = self.clock.period_wall_s
        if t["cycle_s"] > period_wall_s:
            return f"cycle {k} took {t['cycle_s']:.3f} s, longer than the {period_wall_s:g} s period"
        if t["start_error_s"] >= period_wall_s or (t["overrun"] and not self.clock.paced):
            return (f"cycle {k} started {t['start_error_s']:.3f} s late (it took {t['cycle_s']:.3f} s), "
                    f"so it ended past the next deadline")
        slack_s = period_wall_s - t["start_error_s"] - t["cycle_s"]  # what the cycle left of its period
        if self._between_cycles_s >= slack_s:
            return (f"cycle {k} started {t['start_error_s']:.3f} s late and took {t['cycle_s']:.3f} s, and the "
                    f"controller's work after its write (a re-linearisation) took {self._between_cycles_s:.3f} s, "
                    f"past the next deadline")
        recording_s = now_wall - start.started_wall - t["cycle_s"] - self._between_cycles_s
        return (f"cycle {k} started {t['start_error_s']:.3f} s late and took {t['cycle_s']:.3f} s; "
                f"recording it took {recording_s:.3f} s, past the next deadline")

    # -- the driver ------------------------------------------------------------

    def _close_driver(self, t_s: float, why: str) -> None:
        try:
            self.driver.close()
        except DriverError:
            pass
        wait_s = self.reconnect.closed(t_s)
        self.emit("driver_closed", f"{why}; reopening in {wait_s:g} s", t_s)

    def _reopen(self, t_s: float) -> None:
        try:
            self.driver.open()
        except DriverError as e:
            wait_s = self.reconnect.failed(t_s)
            self.emit("reconnect_failed", f"{e}; next try in {wait_s:g} s", t_s)
            return
        self.reconnect.reopened()
        self.emit("reconnect", f"driver {self.config.driver.kind} reopened", t_s)


def recorder_emit(recorder: Recorder | None, clock: Clock):
    """The event path of a run without a journal: the log only, stamped with the plant time by default."""
    recorder = recorder or NoRecorder()

    def emit(kind: str, detail: str, t_s: float | None = None, data=None) -> None:
        recorder.event(clock.plant_time_s() if t_s is None else t_s, kind, detail, data)

    return emit


def dry_runner(config: Config, driver: Driver, controller: Controller, clock: VirtualClock, recorder: Recorder | None,
               scenario, *,
               observers: tuple[Observer, ...] = (), setpoint_m=None, schedule=None,
               summary_only: bool = False) -> Runner:
    """The runner of a dry run or a rehearsal: virtual clock, the driver kept open, commits every 75 cycles.
    ``summary_only``: no log, and the observers read only the record's SUMMARY_FIELDS (ControlCycle)."""
    from qtsd.safety.layer import SafetyLayer

    if summary_only and recorder is not None:
        raise ValueError("a logged run writes the whole record: summary_only needs recorder None")
    cycle = ControlCycle(config, driver, controller, SafetyLayer(config), summary_only=summary_only)
    emit = recorder_emit(recorder, clock)
    operator = Operator(config, cycle.safety, emit, clock.plant_time_s, lambda: cycle.applied_flows_m3s,
                        setpoint_m=setpoint_m if setpoint_m is not None else (schedule(0.0) if schedule else None),
                        schedule=schedule, controller=controller)
    return Runner(config, driver, cycle, clock, operator, emit, recorder=recorder, scenario=scenario,
                  commit_every=DRY_RUN_COMMIT_CYCLES, observers=observers)
