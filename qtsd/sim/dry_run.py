"""The dry-run simulator: the runner against the simulated plant on a virtual clock.

The virtual clock jumps from one cycle to the next, so a run goes as fast as
the CPU allows while the driver, the signal conversion, the controller and the
safety layer are exactly those of a real run (qtsd.runtime.runner).
"""

from __future__ import annotations

import time
from bisect import bisect_right
from dataclasses import dataclass, field

import numpy as np

from drivers import make_driver

from qtsd.config import Config
from qtsd.control import build_controller
from qtsd.recording.writer import Recorder
from qtsd.runtime.clock import VirtualClock
from qtsd.runtime.cycle import SOLVED
from qtsd.runtime.metadata import run_metadata
from qtsd.mode import Mode
from qtsd.runtime.runner import dry_runner
from qtsd.scenario import Scenario

SETTLED_WINDOW_S = 100.0  # offsets are judged over the last 100 s of each setpoint segment
GAIN_ALARM = "model_gain_mismatch"  # qtsd.safety.gain's alarm: in auto, the safe flows
# Availability (issue 19) is judged after the first hour: a run starts away from its operating
# point (the paper's Table II run fills from 60/50/50/40 mm), and the start-up's settling is no
# loss of availability. A run of at most an hour has no such time (its figures are NaN).
AVAILABILITY_FROM_S = 3600.0
AVAILABILITY_BAND_M = 0.001  # both controlled true levels within 1 mm of their setpoints


@dataclass
class SegmentSummary:
    """How one setpoint segment of a dry run went: its offset, ripple and IAE, and the safety layer's interventions."""

    start_s: float
    end_s: float
    setpoint_m: tuple[float, float]
    # Over the segment's last 100 s (SETTLED_WINDOW_S). The offset is the signed mean of h - r, the
    # paper's steady-state offset: noise averages out of it. The ripple is what noise and limit cycles leave.
    offset_h2_m: float  # signed mean of the true h2 - r2
    offset_h4_m: float
    measured_offset_h2_m: float  # signed mean of the measured h2 - r2 (what a log alone can tell)
    measured_offset_h4_m: float
    ripple_h2_m: float  # standard deviation of the true h2
    ripple_h4_m: float
    iae_h2_m_s: float  # integral of |h - r| of the true level over the whole segment
    iae_h4_m_s: float
    # The safety layer's interventions in the segment (add_interventions): when any is not 0, the safety
    # layer, not the controller alone, decided the segment's result.
    cycles_not_auto: int = 0  # cycles whose outputs were not the controller's (safe state, manual)
    trips: int = 0  # high-high trips that latched
    blind_stops: int = 0  # blind trips (trip_blind): pumps stopped because a tank could not be seen
    gain_alarms: int = 0  # model_gain_mismatch raised (in auto the pumps then get the safe flows)

    @property
    def safety_intervened(self) -> bool:
        return bool(self.cycles_not_auto or self.trips or self.blind_stops or self.gain_alarms)


@dataclass
class RunSummary:
    """A dry run's figures: each segment's, the worst limit violations, the solver's failures."""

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
    # The controller's own demand before the clamp (the LQR's may leave the flow limits; Fig. 8(b)).
    demand_flows_m3s: np.ndarray = field(default=None, repr=False)
    flow_limits_m3s: tuple[float, float] = (0.0, np.inf)
    # Per cycle, whether the outputs were not the controller's; and (t_s, name) of each trip or gain alarm
    # as it came on: for the figures (qtsd compare).
    not_auto: np.ndarray = field(default=None, repr=False)
    interventions: list = field(default_factory=list, repr=False)
    # After AVAILABILITY_FROM_S: the share of plant time with both true h2 and h4 within
    # AVAILABILITY_BAND_M of their setpoints, and the share in auto (NaN: the run is not that long).
    share_within_1mm: float = float("nan")
    share_in_auto: float = float("nan")

    @property
    def demand_violations(self) -> int:
        """Cycles in which the controller's own demand left the flow limits (the pumps got the clamped flows)."""
        d = self.demand_flows_m3s
        if d is None:
            return 0
        lo, hi = self.flow_limits_m3s
        # NaN compares False: a cycle without a demand (safe state, failed read) is no violation.
        return int(np.count_nonzero(np.any((d < lo * (1 - 1e-9)) | (d > hi * (1 + 1e-9)), axis=1)))

    @property
    def worst_demand_m3s(self) -> float:
        """The demand farthest outside the flow limits (e.g. 43e-6 above 13.85e-6); NaN: always within."""
        d = self.demand_flows_m3s
        if d is None or not np.isfinite(d).any():
            return float("nan")
        lo, hi = self.flow_limits_m3s
        beyond = np.where(d > hi, d - hi, np.where(d < lo, lo - d, 0.0))
        beyond = np.where(np.isfinite(beyond), beyond, 0.0)
        k = np.unravel_index(np.argmax(beyond), beyond.shape)
        return float(d[k]) if beyond[k] > 0 else float("nan")

    @property
    def speed(self) -> float:
        """Simulated seconds per wall second."""
        return self.duration_s / self.wall_s if self.wall_s > 0 else float("inf")


def _summarise(controller_kind, scenario: Scenario, config: Config, times, levels, measured, flows, setpoints,
               failed, clipped, faults, wall_s, demand=None) -> RunSummary:
    lim = config.limits
    period = config.controller.period_s
    segments = []
    for start, end, sp in scenario.segments():
        seg = (times >= start) & (times < end)
        last = seg & (times >= end - SETTLED_WINDOW_S)
        err2, err4 = levels[:, 1] - sp.h2_m, levels[:, 3] - sp.h4_m
        segments.append(SegmentSummary(
            start_s=start, end_s=end, setpoint_m=(sp.h2_m, sp.h4_m),
            offset_h2_m=float(err2[last].mean()), offset_h4_m=float(err4[last].mean()),
            measured_offset_h2_m=_mean_known(measured[last, 1] - sp.h2_m),
            measured_offset_h4_m=_mean_known(measured[last, 3] - sp.h4_m),
            ripple_h2_m=float(levels[last, 1].std()), ripple_h4_m=float(levels[last, 3].std()),
            iae_h2_m_s=float(np.abs(err2[seg]).sum() * period), iae_h4_m_s=float(np.abs(err4[seg]).sum() * period),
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
        times_s=times, setpoints_m=setpoints, flows_m3s=flows, demand_flows_m3s=demand,
        flow_limits_m3s=(lim.flow_min_m3s, lim.flow_max_m3s),
    )


def availability(times_s, levels_m, setpoints_m, in_auto) -> tuple[float, float]:
    """(share within 1 mm, share in auto) of the cycles after AVAILABILITY_FROM_S; NaN if there are none.
    Per cycle, on the true levels: a cycle counts when both |h2 - r2| and |h4 - r4| are within
    AVAILABILITY_BAND_M (every cycle is one period of plant time)."""
    after = np.asarray(times_s) >= AVAILABILITY_FROM_S
    if not after.any():
        return float("nan"), float("nan")
    err = np.abs(np.asarray(levels_m)[after][:, [1, 3]] - np.asarray(setpoints_m)[after])
    within = np.all(err <= AVAILABILITY_BAND_M, axis=1)
    return float(within.mean()), float(np.asarray(in_auto)[after].mean())


def _mean_known(values) -> float:
    """The mean over the cycles whose channel was read (a failed transmitter reads NaN); NaN if none was."""
    known = values[np.isfinite(values)]
    return float(known.mean()) if known.size else float("nan")


_NAN = float("nan")
_NO_DEMAND = (_NAN, _NAN)  # a cycle without the controller's demand (safe state, failed read)
_NOT_FAILED = frozenset((*SOLVED, "not_run"))  # the statuses of a QP that did not fail (or did not run)


class _Collector:
    """The dry run's observer: what the summary is computed from, cycle by cycle.

    Rows are kept as Python lists and made arrays once at the end (``arrays``): a numpy row assignment
    costs about a microsecond, six of them a cycle."""

    def __init__(self, n_cycles: int):
        self.n_cycles = n_cycles
        self.rows: list[tuple] = []  # (t_s, setpoint, true levels, measured, flows, demand, in auto, not auto)
        self.failed = self.clipped = self.faults = 0
        self.raised: list[tuple[float, str]] = []  # (t_s, trip or gain alarm) as each came on
        self._on: set[str] = set()

    def __call__(self, runner, t_s: float, record: dict, truth: dict | None) -> None:
        mode, trips = record["mode"], record["trips"]  # every cycle's record has both (qtsd.runtime.cycle)
        gain = GAIN_ALARM in (record["alarms"] or ())
        if trips or gain or self._on:  # most cycles: nothing on, and nothing was
            on = set(trips or ())
            if gain:
                on.add(GAIN_ALARM)
            if on != self._on:
                self.raised += [(t_s, name) for name in sorted(on - self._on)]
                self._on = on
        demand, measured = record.get("demand_flows_m3s"), record["levels_m"]
        # Copies of the record's sequences (a record may be reused); the truth at the moment of the measurement.
        self.rows.append((t_s, tuple(record["setpoint_m"]), tuple(truth["levels_m"]),
                          tuple(measured) if None not in measured else [_NAN if v is None else v for v in measured],
                          tuple(record["pump_flow_m3s"]),
                          _NO_DEMAND if demand is None else tuple(demand), mode == "auto", mode != Mode.AUTO))
        # a QP that failed (its flows came from a fallback); not a note on a held setpoint or a kept model
        self.failed += record["qp_status"] not in _NOT_FAILED
        self.clipped += bool(record.get("target_clipped"))
        self.faults += record["fault"] is not None

    def arrays(self):
        """(times, setpoints, true levels, measured levels, flows, demand, in auto, not auto) as arrays."""
        if not self.rows:
            return (np.empty(0), np.empty((0, 2)), np.empty((0, 4)), np.empty((0, 4)), np.empty((0, 2)),
                    np.empty((0, 2)), np.zeros(0, bool), np.zeros(0, bool))
        columns = list(zip(*self.rows))
        return (*(np.array(col, dtype=float) for col in columns[:6]), *(np.array(col, dtype=bool) for col in columns[6:]))


def run_scenario(scenario: Scenario, config: Config, controller_kind: str | None = None,
                 log_path=None, observers=(), summary_only: bool | None = None,
                 make_controller=build_controller) -> RunSummary:
    """One dry run; ``observers`` are told every cycle too (a campaign counts the alarms raised).

    ``summary_only`` (no log): the cycle's record holds only what the summary reads
    (qtsd.runtime.cycle.SUMMARY_FIELDS), and so may the observers read no more; the same summary.
    None (the default): so when nothing but the summary reads the records (no log, no observer): a
    dry run without a log does not assemble the whole record (46 fields a cycle) that nobody reads.
    ``make_controller(config, kind)``: the controller, as build_controller makes it (a campaign's worker
    takes an earlier run's design of the same configuration: qtsd.campaign.worker.Designs)."""
    kind = controller_kind or config.controller.kind
    if summary_only is None:
        summary_only = log_path is None and not observers
    period = config.controller.period_s
    n_cycles = scenario.dry_run_cycles(period)  # refuses 0 cycles and a run too long to hold
    clock = VirtualClock(period)
    driver = make_driver(config, scenario, clock, kind="sim")  # a lab's hardware config runs dry too
    recorder = None
    if log_path is not None:
        recorder = Recorder(log_path, time.time_ns(), run_metadata(config, kind, scenario=scenario))
    collect = _Collector(n_cycles)
    started = time.perf_counter()
    driver.open()
    try:
        runner = dry_runner(config, driver, make_controller(config, kind), clock, recorder, scenario,
                            observers=(collect, *observers), schedule=setpoint_schedule(scenario),
                            summary_only=summary_only)
        runner.emit("start", f"dry run, controller {kind}", 0.0)
        runner.run(n_cycles)
        runner.emit("stop", "end of scenario", n_cycles * period)
    finally:
        driver.close()
        if recorder:
            recorder.close()
    wall = time.perf_counter() - started
    c = collect
    times, setpoints, levels, measured, flows, demand, in_auto, not_auto = c.arrays()
    summary = _summarise(kind, scenario, config, times, levels, measured, flows, setpoints, c.failed,
                         c.clipped, c.faults, wall, demand)
    summary.share_within_1mm, summary.share_in_auto = availability(times, levels, setpoints, in_auto)
    add_interventions(summary, not_auto, c.raised)
    return summary


def add_interventions(summary: RunSummary, not_auto, raised) -> None:
    """The safety layer's interventions, per segment: cycles not in auto, trips, blind stops, gain alarms.

    ``not_auto``: per cycle, the record's mode was not auto; ``raised``: (t_s, name) of each trip
    (high_high:Tn, trip_blind:Tn) and model_gain_mismatch as it came on."""
    summary.not_auto, summary.interventions = np.asarray(not_auto, bool), list(raised)
    t = summary.times_s
    for g in summary.segments:
        seg = (t >= g.start_s) & (t < g.end_s)
        names = [name for when, name in raised if g.start_s <= when < g.end_s]
        g.cycles_not_auto = int(np.count_nonzero(summary.not_auto[seg]))
        g.trips = sum(n.startswith("high_high:") for n in names)
        g.blind_stops = sum(n.startswith("trip_blind:") for n in names)
        g.gain_alarms = names.count(GAIN_ALARM)


def format_interventions(s: RunSummary) -> list[str]:
    """The summary's lines on the safety layer: per segment, what it decided instead of the controller."""
    lines = ["  safety layer   segment          cycles not in auto  trips  blind stops  gain alarms"]
    for g in s.segments:
        lines.append(f"                 {g.start_s:6.0f}-{g.end_s:<6.0f}  {g.cycles_not_auto:18d}  {g.trips:5d}"
                     f"  {g.blind_stops:11d}  {g.gain_alarms:11d}"
                     + ("  <- the safety layer intervened: the result is not the controller's alone" if g.safety_intervened else ""))
    return lines


def setpoint_schedule(scenario: Scenario):
    """t_s -> the scenario's (h2, h4) setpoint at t_s, as Scenario.setpoint_at gives it: the last entry
    whose at_s <= t_s, the first before any (the entries are in order of at_s, the first at 0). Found by
    bisection over tuples made once, not by a walk over every entry in two calls each cycle."""
    times = [s.at_s for s in scenario.setpoint]
    pairs = [(s.h2_m, s.h4_m) for s in scenario.setpoint]
    first = pairs[0]

    def setpoint_at(t_s: float) -> tuple[float, float]:
        return pairs[bisect_right(times, t_s) - 1] if t_s >= 0.0 else first  # NaN: the first, as setpoint_at

    return setpoint_at


def format_summary(s: RunSummary) -> str:
    lines = [f"controller {s.controller}: {s.cycles} cycles, {s.duration_s:g} s simulated in {s.wall_s:.3f} s "
             f"({s.speed:,.0f}x real time)"]
    lines.append("  over each segment's last 100 s: offset = signed mean of h - r (true level; measured),"
                 " ripple = std of the true level")
    lines.append("  segment          setpoint h2/h4 [mm]  offset h2/h4 [mm]  measured h2/h4 [mm]  "
                 "ripple h2/h4 [mm]  IAE h2/h4 [mm*s]")
    for g in s.segments:
        lines.append(
            f"  {g.start_s:6.0f}-{g.end_s:<6.0f}  {g.setpoint_m[0]*1e3:7.1f} {g.setpoint_m[1]*1e3:7.1f}"
            f"      {g.offset_h2_m*1e3:+7.3f} {g.offset_h4_m*1e3:+7.3f}"
            f"    {g.measured_offset_h2_m*1e3:+7.3f} {g.measured_offset_h4_m*1e3:+7.3f}"
            f"      {g.ripple_h2_m*1e3:6.3f} {g.ripple_h4_m*1e3:6.3f}"
            f"    {g.iae_h2_m_s*1e3:9.1f} {g.iae_h4_m_s*1e3:9.1f}"
        )
    lines.append(f"  worst level-limit violation {s.worst_level_violation_m*1e3:.3f} mm, "
                 f"worst flow-limit violation {s.worst_flow_violation_m3s*1e6:.4f} ml/s")
    if s.demand_violations:  # the LQR's own demand, before the clamp (the paper's Fig. 8(b))
        lines.append(f"  the controller's demand before the clamp left the flow limits in {s.demand_violations} "
                     f"cycles (worst {s.worst_demand_m3s*1e6:.2f} ml/s); the pumps got the clamped flows")
    lines.append(f"  failed solves {s.failed_solves}, clipped targets {s.clipped_targets}, faulty cycles {s.faults}")
    lines += format_interventions(s)
    lines.append(_availability_line(s))
    return "\n".join(lines)


def _availability_line(s: RunSummary) -> str:
    if not np.isfinite(s.share_within_1mm):
        return f"  availability: no plant time after the first {AVAILABILITY_FROM_S:.0f} s"
    return (f"  after the first {AVAILABILITY_FROM_S:.0f} s: both h2 and h4 within {AVAILABILITY_BAND_M * 1e3:g} mm "
            f"of the setpoint {s.share_within_1mm:.1%} of the time, in auto {s.share_in_auto:.1%}")
