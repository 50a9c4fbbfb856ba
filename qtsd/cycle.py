"""One control cycle: read -> convert -> control -> decide -> write -> record.

Shared by the dry-run simulator and the daemon; the caller owns the clock and
passes the cycle's time in. What reaches the pumps is decided here, after the
controller: a non-finite or out-of-limit command never reaches a pump, and a
DAQ that fails puts the pumps in the safe state (stopped) for that cycle.
The full safety layer (trips, alarms, NE43 latches) belongs to the daemon.
"""

from __future__ import annotations

import math
import time

from drivers import Driver, DriverError

from .config import Config
from .signals import convert_channels, flow_for_volts, volts_for_flow

SAFE_FLOWS_M3S = (0.0, 0.0)  # pumps stopped


class ControlCycle:
    def __init__(self, config: Config, driver: Driver, controller):
        self.config = config
        self.driver = driver
        self.controller = controller
        self.applied_flows_m3s: tuple[float, float] | None = None  # what the pumps got last cycle

    def _write(self, flows_m3s) -> tuple[tuple[float, float], tuple[float, float], str | None]:
        volts = volts_for_flow(flows_m3s, self.config.pumps)
        try:
            self.driver.write_outputs_v(volts)
        except DriverError as e:
            return volts, (math.nan, math.nan), f"write failed: {e}"
        return volts, tuple(flow_for_volts(volts, self.config.pumps)), None

    def run(self, t_s: float, setpoint_m: tuple[float, float]) -> dict:
        """Run one cycle at time t_s and return its record (the /qtsd/cycle message)."""
        lim = self.config.limits
        record: dict = {"t_s": t_s, "setpoint_m": list(setpoint_m), "fault": None, "fallback": None}
        try:
            raw = self.driver.read_channels_v()
        except DriverError as e:
            self.controller.coast(self.applied_flows_m3s)
            volts, applied, write_fault = self._write(SAFE_FLOWS_M3S)
            self.applied_flows_m3s = applied if write_fault is None else None
            record.update(
                raw_v=[math.nan] * 4, currents_a=[math.nan] * 4, sensor_status=["failed"] * 4,
                levels_m=[math.nan] * 4, mode="safe", qp_status="not_run", compute_s=0.0,
                pump_flow_m3s=list(applied), output_v=list(volts),
                fault=f"read failed: {e}" + (f"; {write_fault}" if write_fault else ""),
            )
            return record
        reading = convert_channels(raw, self.config.sensors)
        started = time.perf_counter()
        result = self.controller.step(reading.levels_m, setpoint_m, self.applied_flows_m3s)
        compute_s = time.perf_counter() - started
        # Two plain floats: numpy's per-call overhead is most of the cost on two values.
        q1, q2 = (float(q) for q in result.flows_m3s)
        if not (math.isfinite(q1) and math.isfinite(q2)):
            command, record["fault"] = SAFE_FLOWS_M3S, "controller gave a non-finite flow"
        else:
            lo, hi = lim.flow_min_m3s, lim.flow_max_m3s
            command = (min(max(q1, lo), hi), min(max(q2, lo), hi))
        volts, applied, write_fault = self._write(command)
        self.applied_flows_m3s = applied if write_fault is None else None
        record.update(
            raw_v=list(raw),
            currents_a=list(reading.currents_a),
            sensor_status=list(reading.status),
            levels_m=list(reading.levels_m),
            estimate_m=result.estimate_m.tolist(),
            disturbance_m=result.disturbance_m.tolist(),
            target_levels_m=result.target_levels_m.tolist(),
            target_flows_m3s=result.target_flows_m3s.tolist(),
            target_clipped=result.target_clipped,
            qp_status=result.qp_status,
            qp_iterations=result.qp_iterations,
            qp_solve_s=result.qp_solve_s,
            planned_flows_m3s=result.planned_flows_m3s.tolist(),
            controller_flows_m3s=result.flows_m3s.tolist(),
            pump_flow_m3s=list(applied),
            output_v=list(volts),
            mode="auto" if record["fault"] is None else "safe",
            fallback=result.fallback,
            compute_s=compute_s,
        )
        if write_fault:
            record["fault"], record["mode"] = write_fault, "safe"
        return record
