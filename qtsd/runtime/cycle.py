"""One control cycle: read -> convert -> screen -> control -> safety -> write -> record.

Shared by the dry-run simulator, the daemon and (in reverse) the replay; the
caller owns the clock and passes the cycle's time in. The controller never
writes to the driver: the safety layer decides what reaches the pumps
(qtsd.safety.layer), and a DAQ that fails puts them in the safe state.

A cycle returns a CycleOutcome: its record (the /qtsd/cycle message) and
its events (alarms, trips, estimator resets, a fault starting or clearing).
``estimator_levels_m`` in the record is what the estimator was fed (NaN for
a channel the safety layer did not trust), so a replay feeds it the same.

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
from dataclasses import dataclass

from drivers import Driver, DriverError

from qtsd.config import Config
from qtsd.control.controller import OffsetFreeMpc, SaturatedLqr
from qtsd.control.mpc import SOLVED_STATUSES
from qtsd.runtime.mode import Mode
from qtsd.safety.layer import CHANNELS, SafetyLayer
from qtsd.plant.signals import convert_channels, flow_for_volts, volts_for_flow

NAN4 = [math.nan] * 4
NAN2 = [math.nan] * 2
SAFE_UNCONFIRMED = Mode.SAFE_UNCONFIRMED  # the safe state was asked for and the driver did not acknowledge it
# Documented input steps of the drivers that do not report one themselves, in shunt volts:
ADAM_4017_STEP_A = 1e-6  # the 4017+ reports mA as +dd.ddd: 1 uA at +-20 mA (ADAM-4000/5000 manuals, appendix B.1)
USB_4716_BITS = 16  # Advantech USB-4716 datasheet: 16-bit analog inputs


def input_resolution_v(driver: Driver, config: Config) -> float | None:
    """The smallest step of a level input, in shunt volts, for the safety layer's stuck check.

    The driver's own figure if it has one (the simulated ADC; a Comedi board's range / maxdata,
    known once it is open), else the module's documented one: 0.001 mA across the shunt for the
    ADAM-4017+, the input range over 2^16 for the USB-4716. None: unknown.
    """
    known = getattr(driver, "input_resolution_v", None)
    if known:
        return float(known)
    kind = config.driver.kind
    if kind == "adam":
        return ADAM_4017_STEP_A * config.sensors.shunt_resistance_ohm
    if kind == "daqnavi":
        from drivers.daqnavi import VALUE_RANGES

        _, lo, hi = VALUE_RANGES[config.driver.input_range]
        return (hi - lo) / 2 ** USB_4716_BITS
    return None
# Statuses of a step whose flows came from this cycle's own plan (UNCONSTRAINED, ACTIVE_SET: see control/mpc.py).
SOLVED = (*SOLVED_STATUSES, "not_used")


@dataclass(frozen=True)
class CycleOutcome:
    record: dict  # the /qtsd/cycle message
    # (kind, detail) of what happened in this cycle, in order; an alarm's change also carries its
    # fields (qtsd.safety.alarms.DataEvent: ``data``)
    events: tuple[tuple[str, str], ...]
    driver_failed: bool  # the read or the write raised DriverError


class ControlCycle:
    def __init__(self, config: Config, driver: Driver, controller: OffsetFreeMpc | SaturatedLqr,
                 safety: SafetyLayer | None = None):
        self.config = config
        self.driver = driver
        self.controller = controller
        self.safety = safety or SafetyLayer(config)
        self.applied_flows_m3s: tuple[float, float] | None = None  # what the pumps got last cycle
        self.driver_failed = False  # the last cycle's read or write raised DriverError
        self._last_fault: str | None = None
        # Upper bounds on what the pumps got while no write was acknowledged (a DAQ holds its outputs).
        self._possible_flows_m3s: tuple[float, float] = (0.0, 0.0)
        # What the outputs hold for certain: the last acknowledged write, as long as every write that
        # failed since asked for the same; None: unknown. A DAQ powers up at 0 V.
        self.outputs_held_v: list[float] | None = [0.0, 0.0]

    def _flows_since_last_cycle(self) -> tuple[float, float]:
        """What the pumps delivered at most since the last cycle, for the blind-time budget."""
        if self.applied_flows_m3s is not None:
            return tuple(self.applied_flows_m3s)
        return self._possible_flows_m3s

    def _write(self, flows_m3s) -> tuple[tuple[float, float], tuple[float, float], str | None]:
        volts = volts_for_flow(flows_m3s, self.config.pumps)
        try:
            self.driver.write_outputs_v(volts)
        except DriverError as e:
            return volts, (math.nan, math.nan), f"write failed: {e}"
        return volts, flow_for_volts(volts, self.config.pumps), None

    def between_cycles(self) -> None:
        """After the record is written: the controller's work that could wait (a re-linearisation)."""
        self.controller.between_cycles()

    def run(self, t_s: float, setpoint_m, mode: Mode = Mode.AUTO, manual_flows_m3s=None,
            forced_safe: str | None = None, stall_s: float | None = None, stall_clock=None) -> CycleOutcome:
        """Run one cycle at time t_s: its record and its events.

        ``mode``: "auto" (the controller), "manual" (``manual_flows_m3s``) or
        "safe"; ``forced_safe`` names a reason the loop has for the safe state.
        A cycle that has taken longer than ``stall_s`` before its write writes
        the safe state instead: its command comes from a stale measurement.
        ``stall_clock`` (seconds) judges it: the wall clock by default; the
        plant's clock on a simulated plant that waits for the loop.
        """
        safety, controller = self.safety, self.controller
        applied = self.applied_flows_m3s
        record: dict = {"t_s": t_s, "setpoint_m": list(setpoint_m), "fault": None, "fallback": None,
                        "controller_reset": False,
                        # what the controller is told the pumps got last period (a replay tells it the same)
                        "previous_flows_m3s": None if applied is None else list(applied)}
        started = time.perf_counter()
        stall_from = stall_clock() if stall_clock is not None else started
        try:
            raw = self.driver.read_channels_v()
            read_fault = None
        except DriverError as e:
            raw, read_fault = None, f"read failed: {e}"
        record["read_s"] = time.perf_counter() - started
        if read_fault is not None:
            controller.coast(self.applied_flows_m3s)
            safety.forget_levels()
            safety.track_blind(t_s, NAN4, self._flows_since_last_cycle(), fresh=False)
            decision = safety.decide(mode, (0.0, 0.0), NAN4, False, read_fault)
            record.update(raw_v=NAN4, currents_a=NAN4, sensor_status=["failed"] * 4, levels_m=NAN4,
                          estimator_levels_m=NAN4, qp_status="not_run", compute_s=0.0, fault=read_fault)
        else:
            reading = convert_channels(raw, self.config.sensors)
            screened = safety.screen(t_s, raw, reading, self.applied_flows_m3s,
                                     input_resolution_v(self.driver, self.config))
            safety.track_blind(t_s, screened, self._flows_since_last_cycle())
            restart = safety.restarted  # channels trusted again: their tanks' estimates restart from them
            t0 = time.perf_counter()
            result = controller.step(screened, setpoint_m, self.applied_flows_m3s, restart)
            if any(restart):
                record["estimator_restarted"] = ",".join(h for h, r in zip(CHANNELS, restart) if r)
            compute_s = time.perf_counter() - t0
            if safety.settle(t_s, screened, result.estimate_m):
                controller.reset()  # the next step starts the estimate from the measurement
                record["controller_reset"] = True
            requested = result.flows_m3s if mode == Mode.AUTO else (manual_flows_m3s or (0.0, 0.0))
            decision = safety.decide(mode, requested, safety.last_levels_m, result.qp_status not in SOLVED,
                                     forced_safe)
            record.update(
                raw_v=list(raw), currents_a=list(reading.currents_a), sensor_status=list(reading.status),
                levels_m=list(reading.levels_m), estimator_levels_m=list(screened), compute_s=compute_s,
            )
            record.update(result.record())
        flows, mode = decision.flows_m3s, decision.mode
        elapsed = (stall_clock or time.perf_counter)() - stall_from
        if stall_s is not None and elapsed > stall_s:
            flows, mode = safety.safe_flows_m3s, Mode.SAFE
            of = "" if stall_clock is None else " of plant time"
            record["fault"] = f"cycle stalled {elapsed:.3f} s{of} before its write (limit {stall_s:.3f} s)"
        t0 = time.perf_counter()
        held = self._flows_since_last_cycle()
        volts, applied, write_fault = self._write(flows)
        record["write_s"] = time.perf_counter() - t0
        self.applied_flows_m3s = applied if write_fault is None else None
        self.driver_failed = read_fault is not None or write_fault is not None
        safe_v = list(volts_for_flow(safety.safe_flows_m3s, self.config.pumps))
        if write_fault is None:
            self.outputs_held_v = list(volts)
        else:
            record["fault"] = write_fault if record["fault"] is None else f"{record['fault']}; {write_fault}"
            if self.outputs_held_v != list(volts):
                # It may have reached some outputs or none: they hold the last acknowledged value or
                # this one. The blind-time budget counts the larger of the two.
                self.outputs_held_v = None
                failed = flow_for_volts(volts, self.config.pumps)
                self._possible_flows_m3s = (max(held[0], failed[0]), max(held[1], failed[1]))
        held_v = self.outputs_held_v
        if held_v is not None and write_fault is not None:
            applied = flow_for_volts(held_v, self.config.pumps)  # known: what they were last told
            self._possible_flows_m3s = applied
        if self.driver_failed:
            # safe only if the outputs are known to hold the safe state (acknowledged, and unchanged since)
            mode = Mode.SAFE if held_v == safe_v else Mode.SAFE_UNCONFIRMED
        safety.set_alarm("outputs_unconfirmed", held_v is None,
                         f"the pump outputs are unknown since a write failed: {write_fault}")
        record.update(pump_flow_m3s=list(applied), output_v=NAN2 if held_v is None else list(held_v), mode=mode,
                      alarms=sorted(safety.alarms), unacknowledged=safety.register.unacknowledged(),
                      trips=decision.trips)
        events = [*decision.events, *safety.take_events()]
        if record["fault"] != self._last_fault:
            events.append(("fault", record["fault"]) if record["fault"] else ("fault_cleared", self._last_fault))
            self._last_fault = record["fault"]
        return CycleOutcome(record, tuple(events), self.driver_failed)
