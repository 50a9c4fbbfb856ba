"""Dry run of an identification experiment: the pumps in manual mode on a virtual clock.

The cycle is the daemon's manual mode without the controller: read the DAQ,
convert with qtsd.signals, write the operator's flows as volts, record. The
log follows the standard contract (mode "manual", qp_status "not_run") and
says in its metadata which experiment it holds, so ``qtsd identify`` needs
no flag for it.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass

from drivers import DriverError
from drivers.sim import SimDriver

from .. import __version__, events
from ..config import Config
from ..recorder import Recorder
from ..scenario import Scenario
from ..signals import convert_channels, flow_for_volts, volts_for_flow
from ..simulate import VirtualClock
from .experiments import Plan, plan


def manual_cycle(driver, config: Config, t_s: float, flows_m3s, setpoint_m) -> dict:
    """One manual-mode cycle: the pumps get the operator's flows, the levels are logged."""
    record: dict = {"t_s": t_s, "setpoint_m": list(setpoint_m), "mode": "manual", "qp_status": "not_run",
                    "fault": None, "fallback": None}
    started = time.perf_counter()
    try:
        raw = driver.read_channels_v()
        reading = convert_channels(raw, config.sensors)
        record.update(raw_v=list(raw), currents_a=list(reading.currents_a),
                      sensor_status=list(reading.status), levels_m=list(reading.levels_m))
    except DriverError as e:
        flows_m3s = (0.0, 0.0)  # a DAQ that cannot be read stops the pumps, in manual mode too
        record.update(raw_v=[math.nan] * 4, currents_a=[math.nan] * 4, sensor_status=["failed"] * 4,
                      levels_m=[math.nan] * 4, mode="safe", fault=f"read failed: {e}")
    volts = volts_for_flow(flows_m3s, config.pumps)
    try:
        driver.write_outputs_v(volts)
        applied = flow_for_volts(volts, config.pumps)
    except DriverError as e:
        applied = (math.nan, math.nan)
        record.update(mode="safe", fault=(record["fault"] + "; " if record["fault"] else "") + f"write failed: {e}")
    record.update(pump_flow_m3s=list(applied), output_v=list(volts), compute_s=time.perf_counter() - started)
    return record


@dataclass
class Rehearsal:
    plan: Plan
    cycles: int
    final_levels_m: tuple[float, float, float, float]  # the true plant at the end


def rehearse(kind: str, log_path, scenario: Scenario, config: Config, period_s: float | None = None) -> Rehearsal:
    """Dry run of experiment ``kind`` on the plant of ``scenario``, logged to ``log_path``."""
    return run_plan(plan(kind, scenario, config, period_s), log_path, config)


def run_plan(p: Plan, log_path, config: Config) -> Rehearsal:
    """Dry run of a plan (also one changed by hand, e.g. to rehearse a mistake)."""
    kind = p.experiment.kind
    config = config.model_copy(update={"controller": config.controller.model_copy(update={"period_s": p.period_s})})
    clock = VirtualClock()
    driver = SimDriver(p.scenario, config, clock)
    metadata = {
        "version": __version__,
        "controller": "manual",
        "config": config.model_dump_json(),
        "scenario": p.scenario.model_dump_json(),
        "experiment": json.dumps({"kind": kind, "period_s": p.period_s,
                                  "phases": [[ph.start_s, list(ph.flows_m3s)] for ph in p.phases]}),
    }
    n_cycles = int(math.floor(p.scenario.duration_s / p.period_s + 1e-9)) + 1
    sp = p.scenario.setpoint[0]
    pending = sorted(p.scenario.event, key=lambda e: e.at_s)
    last_fault, step = None, -1
    # Steps as the daemon's `qtsd ctl experiment` logs them: flows and how long each is held.
    ends = [ph.start_s for ph in p.phases[1:]] + [p.scenario.duration_s]
    steps = [(ph.flows_m3s, end - ph.start_s) for ph, end in zip(p.phases, ends)]
    with Recorder(log_path, time.time_ns(), metadata) as recorder:
        driver.open()
        try:
            recorder.event(0.0, "start", f"identification dry run: {kind} ({p.experiment.setup})")
            recorder.event(0.0, "experiment_start", *events.experiment_start(kind, steps))
            for k in range(n_cycles):
                t = k * p.period_s
                clock.t_s = t
                while pending and pending[0].at_s <= t:
                    e = pending.pop(0)
                    recorder.event(e.at_s, e.kind, *events.scenario_event(e))
                while step + 1 < len(p.phases) and p.phases[step + 1].start_s <= t:
                    step += 1
                    recorder.event(t, "experiment_step", *events.experiment_step(kind, step, *steps[step]))
                flows = p.phases[step].flows_m3s
                plant = driver.plant_state()
                record = manual_cycle(driver, config, t, flows, (sp.h2_m, sp.h4_m))
                recorder.write("/qtsd/cycle", t, record)
                recorder.write("/qtsd/sim/plant", t, plant)
                if record["fault"] != last_fault:
                    recorder.event(t, "fault" if record["fault"] else "fault_cleared", record["fault"] or last_fault)
                last_fault = record["fault"]
            recorder.event(t, "experiment_end", *events.experiment_end(kind, "complete"))
            recorder.event(t, "stop", "end of experiment")
        finally:
            driver.close()
    return Rehearsal(p, n_cycles, tuple(driver.plant.levels_m))
