"""The dry-run simulator: the control cycle against the simulated plant on a virtual clock.

The virtual clock jumps from one cycle to the next, so a run goes as fast as
the CPU allows while the driver, the signal conversion and the controller are
exactly those of a real run.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from drivers.sim import SimDriver

from . import __version__
from .config import Config
from .control import build_controller
from .cycle import ControlCycle
from .events import scenario_event
from .recorder import Recorder
from .scenario import Scenario

SETTLED_WINDOW_S = 100.0  # offsets are judged over the last 100 s of each setpoint segment
# A dry run commits its log every 75 cycles (5 min of plant time at 4 s), not every cycle as the
# daemon does: a dry run can be run again from its scenario and seed, so a crash loses nothing
# that cannot be had back, and larger chunks compress to half the size at less cost per cycle.
DRY_RUN_COMMIT_CYCLES = 75


class VirtualClock:
    def __init__(self):
        self.t_s = 0.0

    def __call__(self) -> float:
        return self.t_s


@dataclass
class SegmentSummary:
    start_s: float
    end_s: float
    setpoint_m: tuple[float, float]
    offset_h2_m: float  # mean |h2 - r2| of the true level over the segment's last 100 s
    offset_h4_m: float
    iae_h2_m_s: float  # integral of |h - r| over the whole segment
    iae_h4_m_s: float


@dataclass
class RunSummary:
    controller: str
    segments: list[SegmentSummary]
    worst_level_violation_m: float  # how far any true level went outside the level limits (0: never)
    worst_flow_violation_m3s: float  # how far any commanded flow went outside the flow limits
    failed_solves: int
    clipped_targets: int
    faults: int
    cycles: int
    wall_s: float
    duration_s: float
    true_levels_m: np.ndarray = field(repr=False)  # cycles x 4, for plots
    times_s: np.ndarray = field(repr=False)
    setpoints_m: np.ndarray = field(repr=False)
    flows_m3s: np.ndarray = field(repr=False)

    @property
    def speed(self) -> float:
        """Simulated seconds per wall second."""
        return self.duration_s / self.wall_s if self.wall_s > 0 else float("inf")


def _summarise(controller_kind, scenario: Scenario, config: Config, times, levels, flows, setpoints,
               failed, clipped, faults, wall_s) -> RunSummary:
    lim = config.limits
    period = config.controller.period_s
    segments = []
    for start, end, sp in scenario.segments():
        seg = (times >= start) & (times < end)
        last = seg & (times >= end - SETTLED_WINDOW_S)
        err2 = np.abs(levels[:, 1] - sp.h2_m)
        err4 = np.abs(levels[:, 3] - sp.h4_m)
        segments.append(SegmentSummary(
            start_s=start, end_s=end, setpoint_m=(sp.h2_m, sp.h4_m),
            offset_h2_m=float(err2[last].mean()), offset_h4_m=float(err4[last].mean()),
            iae_h2_m_s=float(err2[seg].sum() * period), iae_h4_m_s=float(err4[seg].sum() * period),
        ))
    level_violation = max(0.0, float(np.max(lim.level_min_m - levels)), float(np.max(levels - lim.level_max_m)))
    commanded = flows[np.isfinite(flows)]
    running = commanded[commanded != 0.0]  # a pump stopped by the safe state is not a flow-limit violation
    flow_violation = max(0.0, float(np.max(lim.flow_min_m3s - running, initial=0.0)),
                         float(np.max(running - lim.flow_max_m3s, initial=0.0)))
    return RunSummary(
        controller=controller_kind, segments=segments, worst_level_violation_m=level_violation,
        worst_flow_violation_m3s=flow_violation, failed_solves=failed, clipped_targets=clipped, faults=faults,
        cycles=len(times), wall_s=wall_s, duration_s=scenario.duration_s, true_levels_m=levels,
        times_s=times, setpoints_m=setpoints, flows_m3s=flows,
    )


def run_scenario(scenario: Scenario, config: Config, controller_kind: str | None = None,
                 log_path=None) -> RunSummary:
    kind = controller_kind or config.controller.kind
    controller = build_controller(config, kind)
    clock = VirtualClock()
    driver = SimDriver(scenario, config, clock)
    recorder = None
    if log_path is not None:
        metadata = {
            "version": __version__,
            "controller": kind,
            "config": config.model_dump_json(),
            "scenario": scenario.model_dump_json(),
        }
        recorder = Recorder(log_path, time.time_ns(), metadata)
    period = config.controller.period_s
    n_cycles = scenario.dry_run_cycles(period)  # refuses 0 cycles and a run too long to hold
    times = np.empty(n_cycles)
    levels = np.empty((n_cycles, 4))
    flows = np.empty((n_cycles, 2))
    setpoints = np.empty((n_cycles, 2))
    failed = clipped = faults = 0
    pending_events = sorted(scenario.event, key=lambda e: e.at_s)
    started = time.perf_counter()
    driver.open()
    try:
        cycle = ControlCycle(config, driver, controller)
        if recorder:
            recorder.event(0.0, "start", f"dry run, controller {kind}")
        for k in range(n_cycles):
            t = k * period
            clock.t_s = t
            while pending_events and pending_events[0].at_s <= t:
                e = pending_events.pop(0)
                if recorder:
                    recorder.event(e.at_s, e.kind, *scenario_event(e))
            sp = scenario.setpoint_at(t)
            plant = driver.plant_state()  # the truth at the moment of the measurement
            record = cycle.run(t, (sp.h2_m, sp.h4_m))
            times[k], setpoints[k] = t, (sp.h2_m, sp.h4_m)
            levels[k] = plant["levels_m"]
            flows[k] = record["pump_flow_m3s"]
            failed += record["fallback"] is not None
            clipped += bool(record.get("target_clipped"))
            faults += record["fault"] is not None
            if recorder:
                for event_kind, detail in cycle.events:
                    recorder.event(t, event_kind, detail)
                recorder.write("/qtsd/cycle", t, record)
                recorder.write("/qtsd/sim/plant", t, plant)
                if (k + 1) % DRY_RUN_COMMIT_CYCLES == 0:
                    recorder.commit()
            cycle.events.clear()
        if recorder:
            recorder.event(n_cycles * period, "stop", "end of scenario")
    finally:
        driver.close()
        if recorder:
            recorder.close()
    wall = time.perf_counter() - started
    return _summarise(kind, scenario, config, times, levels, flows, setpoints, failed, clipped, faults, wall)


def format_summary(s: RunSummary) -> str:
    lines = [f"controller {s.controller}: {s.cycles} cycles, {s.duration_s:g} s simulated in {s.wall_s:.3f} s "
             f"({s.speed:,.0f}x real time)"]
    lines.append("  segment          setpoint h2/h4 [mm]  offset h2/h4 [mm] (last 100 s)  IAE h2/h4 [mm*s]")
    for g in s.segments:
        lines.append(
            f"  {g.start_s:6.0f}-{g.end_s:<6.0f}  {g.setpoint_m[0]*1e3:7.1f} {g.setpoint_m[1]*1e3:7.1f}"
            f"        {g.offset_h2_m*1e3:7.3f} {g.offset_h4_m*1e3:7.3f}"
            f"                 {g.iae_h2_m_s*1e3:9.1f} {g.iae_h4_m_s*1e3:9.1f}"
        )
    lines.append(f"  worst level-limit violation {s.worst_level_violation_m*1e3:.3f} mm, "
                 f"worst flow-limit violation {s.worst_flow_violation_m3s*1e6:.4f} ml/s")
    lines.append(f"  failed solves {s.failed_solves}, clipped targets {s.clipped_targets}, faulty cycles {s.faults}")
    return "\n".join(lines)
