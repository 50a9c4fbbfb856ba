"""One control cycle in three phases the runner calls in order: read, update, write.

- ``read``: the driver's read, the conversion to currents and levels
  (qtsd.plant.signals), the safety layer's screening and its bounds on the
  levels it cannot see; a ``Reading``.
- ``update``: the controller's step and the safety layer's decision. Pure: no
  I/O and no clock; a ``Decided``.
- ``write``: the outputs, the output latch (qtsd.runtime.latch), and the
  cycle's record and events; a ``CycleOutcome``.

Shared by the dry-run simulator, the daemon and (in reverse) the replay; the
caller owns the clock and passes the cycle's time in. The controller never
writes to the driver: the safety layer decides what reaches the pumps
(qtsd.safety.layer), and a DAQ that fails puts them in the safe state.

A cycle's record is the /qtsd/cycle message; its events are alarms, trips,
estimator resets, a fault starting or clearing. ``estimator_levels_m`` in the
record is what the estimator was fed (NaN for a channel the safety layer did
not trust), so a replay feeds it the same.

``mode`` in the record is ``safe`` only when the outputs are known to hold the
safe state: the driver acknowledged that write, and every write that failed
since asked for the same. A failed write of anything else leaves the outputs
unknown: the mode is then ``safe_unconfirmed``, ``output_v`` and
``pump_flow_m3s`` are NaN (not the command that failed), and the alarm
``outputs_unconfirmed`` stays until a write succeeds.
"""

from __future__ import annotations

import math
import time
from typing import Any, Callable, NamedTuple

from drivers import Driver, DriverError

from qtsd.config import Config
from qtsd.control.mpc import SOLVED_STATUSES
from qtsd.mode import Mode
from qtsd.plant.signals import ChannelReading, convert_channels, volts_for_flow
from qtsd.record import STEP_FIELDS
from qtsd.runtime.latch import OutputLatch
from qtsd.runtime.protocols import Controller
from qtsd.safety.layer import CHANNELS, Decision, SafetyLayer

NAN4 = [math.nan] * 4
NAN2 = [math.nan] * 2
NO_RESTART = (False,) * 4
SAFE_UNCONFIRMED = Mode.SAFE_UNCONFIRMED  # the safe state was asked for and the driver did not acknowledge it
# Statuses of a step whose flows came from this cycle's own plan (UNCONSTRAINED, ACTIVE_SET: see control/mpc.py).
SOLVED = (*SOLVED_STATUSES, "not_used")
# The record's fields a dry run's summary reads (qtsd.sim.dry_run._Collector; a campaign's alarm count
# reads ``alarms``): all a cycle assembles when nothing is logged and no other observer reads the record
# (ControlCycle's ``summary_only``). The rest of the record, the controller's part above all, is most of
# its cost (issue 21).
SUMMARY_FIELDS = ("t_s", "setpoint_m", "fault", "levels_m", "pump_flow_m3s", "mode", "alarms", "trips",
                  "qp_status", "target_clipped", "demand_flows_m3s")
_SUMMARY_STEP_GETTERS = tuple((f.name, f.from_step) for f in STEP_FIELDS
                              if f.name in SUMMARY_FIELDS and f.from_step is not None)


class Reading(NamedTuple):
    """What the read phase gives the update phase: the measurement, screened. (Immutable, as a frozen
    dataclass is, and made at a quarter of one's cost: 0.5 against 2 us, every cycle.)"""

    t_s: float
    raw_v: tuple[float, ...] | None  # None: the read failed (``fault`` says how)
    signals: ChannelReading | None  # currents, NE43 status, levels
    screened_m: tuple[float, ...]  # what the estimator may use: NaN for a channel that is not a measurement
    restart: tuple[bool, ...]  # channels trusted again: their tanks' estimates restart from them
    previous_flows_m3s: tuple[float, float] | None  # what the pumps got last period (None: unknown)
    fault: str | None
    read_s: float  # the driver's read
    stall_from: float  # when the cycle began, on the clock a stall is judged on
    ended: float  # perf_counter at the end of the phase: the update's work runs from here


new_reading = tuple.__new__  # a Reading from its ten fields in order (qtsd.safety.blind's new_anchor does the same)


class Decided(NamedTuple):
    """What the update phase gives the write phase: the safety layer's decision and its grounds."""

    reading: Reading
    setpoint_m: tuple[float, float]
    decision: Decision  # the flows, the mode, the trips, the events
    step: Any  # the controller's StepResult; None: the read failed and the controller coasted
    controller_reset: bool  # the estimate diverged: the next step starts it from the measurement


class CycleOutcome(NamedTuple):
    """What one cycle gives the runner: its record, its events, and whether the driver failed. (A NamedTuple,
    as Reading is: made every cycle.)"""

    record: dict  # the /qtsd/cycle message
    # (kind, detail) of what happened in this cycle, in order; an alarm's change also carries its
    # fields (qtsd.safety.alarms.DataEvent: ``data``)
    events: tuple[tuple[str, str], ...]
    driver_failed: bool  # the read or the write raised DriverError
    fault: str | None = None  # the record's ``fault``


def _stalled(reading: Reading, stall_s: float, stall_clock: Callable[[], float] | None) -> str | None:
    """Why the cycle may not write its command (it has taken longer than ``stall_s``), or None."""
    elapsed = (stall_clock or time.perf_counter)() - reading.stall_from
    if elapsed <= stall_s:
        return None
    of = "" if stall_clock is None else " of plant time"
    return f"cycle stalled {elapsed:.3f} s{of} before its write (limit {stall_s:.3f} s)"


def _adaptation_events(step) -> list[tuple[str, str]]:
    """model.adaptation's event: its advice changed, or the model adopted an estimate (the step says so)."""
    changed = getattr(step, "adaptation_changed", None)
    return [("adaptation", changed)] if changed else []


class ControlCycle:
    """The cycle's three phases over one driver, controller and safety layer; the runner calls them."""

    def __init__(self, config: Config, driver: Driver, controller: Controller, safety: SafetyLayer | None = None,
                 summary_only: bool = False):
        self.config = config
        # True: the record holds SUMMARY_FIELDS only (a dry run that logs nothing, for its summary)
        self.summary_only = summary_only
        self.driver = driver
        self.controller = controller
        self.safety = safety or SafetyLayer(config)
        self.latch = OutputLatch(config.pumps)
        self.driver_failed = False  # the last cycle's read or write raised DriverError
        self._last_fault: str | None = None
        self._safe_v = list(volts_for_flow(self.safety.safe_flows_m3s, config.pumps))

    applied_flows_m3s = property(lambda self: self.latch.applied_flows_m3s,
                                 lambda self, flows: setattr(self.latch, "applied_flows_m3s", flows),
                                 doc="What the pumps got last cycle (None: unknown, a write failed).")
    outputs_held_v = property(lambda self: self.latch.held_v, lambda self, v: setattr(self.latch, "held_v", v),
                              doc="What the outputs hold for certain (None: unknown).")

    def read(self, t_s: float, stall_clock: Callable[[], float] | None = None) -> Reading:
        """Phase 1 at time t_s: read the driver, convert, screen, bring the blind bounds to t_s.

        ``stall_clock``: what a stall before the write is judged on (the write phase's ``stall_s``).
        """
        safety, previous = self.safety, self.latch.applied_flows_m3s
        started = time.perf_counter()
        stall_from = stall_clock() if stall_clock is not None else started
        try:
            raw = self.driver.read_channels_v()
        except DriverError as e:
            read_s = time.perf_counter() - started
            safety.forget_levels()
            safety.track_blind(t_s, NAN4, self.latch.delivered_at_most_m3s(), fresh=False)
            return Reading(t_s, None, None, tuple(NAN4), NO_RESTART, previous, f"read failed: {e}", read_s,
                           stall_from, time.perf_counter())
        read_s = time.perf_counter() - started
        signals = convert_channels(raw, self.config.sensors)
        screened = safety.screen(t_s, raw, signals, previous, self.driver.input_resolution_v)
        safety.track_blind(t_s, screened, self.latch.delivered_at_most_m3s())
        # Reading(...) as the NamedTuple's own __new__ makes it (every field given), without its Python frame
        return new_reading(Reading, (t_s, raw, signals, screened, safety.restarted, previous, None, read_s, stall_from,
                                     time.perf_counter()))

    def update(self, reading: Reading, setpoint_m, mode: Mode = Mode.AUTO, manual_flows_m3s=None,
               forced_safe: str | None = None) -> Decided:
        """Phase 2, pure: the controller's step on the screened levels, and the safety layer's decision.

        ``mode``: "auto" (the controller), "manual" (``manual_flows_m3s``) or
        "safe"; ``forced_safe`` names a reason the loop has for the safe state.
        """
        safety, controller = self.safety, self.controller
        if reading.fault is not None:  # no measurement: the estimate runs on, the pumps go safe
            controller.coast(reading.previous_flows_m3s)
            decision = safety.decide(mode, (0.0, 0.0), NAN4, False, reading.fault)
            return Decided(reading, setpoint_m, decision, None, False)
        result = controller.step(reading.screened_m, setpoint_m, reading.previous_flows_m3s, reading.restart)
        reset = safety.settle(reading.t_s, reading.screened_m, result.estimate_m)
        if reset:
            controller.reset()  # the next step starts the estimate from the measurement
        requested = result.flows_m3s if mode == Mode.AUTO else (manual_flows_m3s or (0.0, 0.0))
        decision = safety.decide(mode, requested, safety.last_levels_m, result.qp_status not in SOLVED, forced_safe)
        return Decided(reading, setpoint_m, decision, result, reset)

    def write(self, decided: Decided, stall_s: float | None = None, stall_clock: Callable[[], float] | None = None,
              timing: Callable[[], dict | None] | None = None) -> CycleOutcome:
        """Phase 3: write the outputs, keep the latch, and make the record and the events.

        A cycle that has taken longer than ``stall_s`` before its write writes
        the safe state instead: its command comes from a stale measurement.
        ``stall_clock`` (seconds) judges it: the wall clock by default; the
        plant's clock on a simulated plant that waits for the loop.
        ``timing``: the runner's timing fields of the record (None: none).
        """
        started = time.perf_counter()
        safety, reading = self.safety, decided.reading
        flows, mode, fault = decided.decision.flows_m3s, decided.decision.mode, reading.fault
        stalled = None if stall_s is None else _stalled(reading, stall_s, stall_clock)
        if stalled is not None:
            flows, mode, fault = safety.safe_flows_m3s, Mode.SAFE, stalled
        volts = volts_for_flow(flows, self.config.pumps)
        try:
            self.driver.write_outputs_v(volts)
            write_fault = None
        except DriverError as e:
            write_fault = f"write failed: {e}"
        write_s = time.perf_counter() - started
        applied, held_v = self.latch.written(volts, write_fault is None)
        self.driver_failed = reading.fault is not None or write_fault is not None
        if self.driver_failed:
            # safe only if the outputs are known to hold the safe state (acknowledged, and unchanged since)
            mode = Mode.SAFE if held_v == self._safe_v else SAFE_UNCONFIRMED
        if write_fault is not None:
            fault = write_fault if fault is None else f"{fault}; {write_fault}"
        # the sentence only when the alarm is on: set_alarm reads no detail of an alarm that is off
        safety.set_alarm("outputs_unconfirmed", held_v is None,
                         "" if held_v is not None else f"the pump outputs are unknown since a write failed: {write_fault}")
        record = self._record(decided, mode, fault, started - reading.ended, write_s, applied, held_v,
                              None if timing is None else timing())
        events = [*decided.decision.events, *safety.take_events(), *_adaptation_events(decided.step)]
        if fault != self._last_fault:
            events.append(("fault", fault) if fault else ("fault_cleared", self._last_fault))
            self._last_fault = fault
        return CycleOutcome(record, tuple(events), self.driver_failed, fault)

    def _record(self, decided: Decided, mode: Mode, fault: str | None, compute_s: float, write_s: float,
                applied, held_v, timing: dict | None) -> dict:
        """The /qtsd/cycle record, in the one place it is made (field by field: qtsd.record)."""
        if self.summary_only:
            return self._summary_record(decided, mode, fault, applied)
        r, safety = decided.reading, self.safety
        previous = r.previous_flows_m3s
        head = {"t_s": r.t_s, "setpoint_m": list(decided.setpoint_m), "fault": fault, "fallback": None,
                "controller_reset": decided.controller_reset,
                # what the controller is told the pumps got last period (a replay tells it the same)
                "previous_flows_m3s": None if previous is None else list(previous), "read_s": r.read_s}
        tail = {"write_s": write_s, "pump_flow_m3s": list(applied), "output_v": NAN2 if held_v is None else list(held_v),
                "mode": mode, "alarms": sorted(safety.alarms), "unacknowledged": safety.register.unacknowledged(),
                "trips": decided.decision.trips, **(timing or {})}
        if decided.step is None:  # the read failed: nothing was measured, the controller coasted
            return {**head, "raw_v": NAN4, "currents_a": NAN4, "sensor_status": ["failed"] * 4, "levels_m": NAN4,
                    "estimator_levels_m": NAN4, "qp_status": "not_run", "compute_s": 0.0, **tail}
        s = r.signals
        if True in r.restart:
            head["estimator_restarted"] = ",".join(h for h, again in zip(CHANNELS, r.restart) if again)
        return {**head, "raw_v": list(r.raw_v), "currents_a": list(s.currents_a), "sensor_status": list(s.status),
                "levels_m": list(s.levels_m), "estimator_levels_m": list(r.screened_m), "compute_s": compute_s,
                **decided.step.record(), **tail}

    def _summary_record(self, decided: Decided, mode: Mode, fault: str | None, applied) -> dict:
        """SUMMARY_FIELDS of the record, each the value the whole record (_record) gives it."""
        r, step = decided.reading, decided.step
        common = {"t_s": r.t_s, "setpoint_m": list(decided.setpoint_m), "fault": fault, "pump_flow_m3s": list(applied),
                  "mode": mode, "alarms": sorted(self.safety.alarms), "trips": decided.decision.trips}
        if step is None:  # as _record has it: nothing measured, the controller coasted, no step fields
            return {**common, "levels_m": NAN4, "qp_status": "not_run"}
        common["levels_m"] = list(r.signals.levels_m)
        for name, value_of in _SUMMARY_STEP_GETTERS:  # into this dict: no comprehension's dict to merge
            common[name] = value_of(step)
        return common

    def between_cycles(self) -> None:
        """After the record is written: the controller's work that could wait (a re-linearisation)."""
        self.controller.between_cycles()

    def run(self, t_s: float, setpoint_m, mode: Mode = Mode.AUTO, manual_flows_m3s=None,
            forced_safe: str | None = None, stall_s: float | None = None, stall_clock=None) -> CycleOutcome:
        """The three phases at once, for a caller without a runner (a test, a tool): see each phase."""
        reading = self.read(t_s, stall_clock)
        decided = self.update(reading, setpoint_m, mode, manual_flows_m3s, forced_safe)
        return self.write(decided, stall_s, stall_clock)
