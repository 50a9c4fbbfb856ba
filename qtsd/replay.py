"""`qtsd replay`: the estimator, target and MPC run again on the recorded measurements.

Each /qtsd/cycle record is fed to a fresh controller in log order, as the
loop fed it: a cycle whose read failed (``qp_status`` "not_run") coasts the
observer; any other steps it with the levels the estimator was fed
(``estimator_levels_m``: NaN where the safety layer did not trust a channel;
``levels_m`` in logs older than that field) and the setpoint. Either way the
controller is told the flows the pumps got the cycle before (the previous
record's ``pump_flow_m3s``; None when it is missing or failed, and for the
first cycle). A record with ``controller_reset`` resets it after that cycle,
as the loop did; in a log without that field, a ``controller_reset`` event
resets it before the next cycle. With the recorded configuration this is a determinism check: every
command must come back within ``DETERMINISM_TOLERANCE_M3S``.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from .config import Config
from .control import build_controller
from .logs import Run
from .recorder import Recorder

DETERMINISM_TOLERANCE_M3S = 1e-9  # the bound; PIQP at its tolerances repeats to ~1e-15


@dataclass
class ReplayReport:
    source: str
    same_config: bool  # replayed with the recorded configuration
    controller: str
    cycles: int
    compared: int  # cycles with a recorded controller command to compare with
    coasted: int  # cycles whose read had failed
    resets: int
    max_abs_diff_m3s: tuple[float, float]  # per pump, |replayed - recorded|
    mean_abs_diff_m3s: tuple[float, float]
    mean_diff_m3s: tuple[float, float]  # per pump, replayed - recorded: the offset of the new commands
    differing_cycles: int  # cycles where a pump differs by more than the tolerance
    first_difference_s: float | None  # t_s of the first such cycle
    wall_s: float
    replayed: list[dict] = field(repr=False, default_factory=list)  # the cycle records as the replay made them

    @property
    def reproduced(self) -> bool:
        return self.compared > 0 and self.differing_cycles == 0

    @property
    def cycles_per_s(self) -> float:
        return self.cycles / self.wall_s if self.wall_s > 0 else math.inf


def _applied(flows):
    """Flows a controller can be told: None when unknown (missing, or a failed write)."""
    if flows is None or not all(math.isfinite(v) for v in flows):
        return None
    return tuple(flows)


def _previous_flows(record: dict | None):
    return None if record is None else _applied(record.get("pump_flow_m3s"))


def _replayed_record(record: dict, result, compute_s: float) -> dict:
    out = dict(record)
    out.update(
        estimate_m=result.estimate_m.tolist(), disturbance_m=result.disturbance_m.tolist(),
        target_levels_m=result.target_levels_m.tolist(), target_flows_m3s=result.target_flows_m3s.tolist(),
        target_clipped=bool(result.target_clipped), qp_status=result.qp_status,
        qp_iterations=int(result.qp_iterations), qp_solve_s=float(result.qp_solve_s),
        planned_flows_m3s=result.planned_flows_m3s.tolist(), controller_flows_m3s=result.flows_m3s.tolist(),
        fallback=result.fallback, compute_s=compute_s,
    )
    return out


def replay(run: Run, config: Config | None = None, source: str = "") -> ReplayReport:
    """Replay ``run`` with ``config`` (None: the recorded configuration)."""
    same = config is None or config == run.config
    config = config or run.config
    kind = run.controller if same else config.controller.kind
    controller = build_controller(config, kind)
    previous = None
    replayed, diffs, times = [], [], []
    coasted = resets = 0
    flagged = False  # the records carry controller_reset themselves
    started = time.perf_counter()
    for topic, message in run.messages:
        if topic == "/qtsd/event":
            if message.get("kind") == "controller_reset" and not flagged:
                controller.reset()
                resets += 1
            continue
        if topic != "/qtsd/cycle":
            continue
        # the record says what the controller was told; older logs: the previous record's flows
        applied = _applied(message["previous_flows_m3s"]) if "previous_flows_m3s" in message else _previous_flows(previous)
        if message.get("qp_status") == "not_run":
            controller.coast(applied)
            coasted += 1
            replayed.append(dict(message))
        else:
            t0 = time.perf_counter()
            result = controller.step(message.get("estimator_levels_m", message["levels_m"]), message["setpoint_m"],
                                     applied)
            replayed.append(_replayed_record(message, result, time.perf_counter() - t0))
            recorded = message.get("controller_flows_m3s")
            if recorded is not None:
                diffs.append(np.asarray(result.flows_m3s, dtype=float) - np.asarray(recorded, dtype=float))
                times.append(message["t_s"])
        if "controller_reset" in message:
            flagged = True
            if message["controller_reset"]:
                controller.reset()
                resets += 1
        previous = message
    wall = time.perf_counter() - started
    d = np.array(diffs).reshape(-1, 2)
    differs = np.any(np.abs(d) > DETERMINISM_TOLERANCE_M3S, axis=1)
    if len(d):
        max_abs, mean_abs, mean = np.abs(d).max(axis=0), np.abs(d).mean(axis=0), d.mean(axis=0)
    else:
        max_abs = mean_abs = mean = np.zeros(2)
    return ReplayReport(
        source=source, same_config=same, controller=kind, cycles=len(replayed), compared=len(d),
        coasted=coasted, resets=resets, max_abs_diff_m3s=tuple(max_abs.tolist()),
        mean_abs_diff_m3s=tuple(mean_abs.tolist()), mean_diff_m3s=tuple(mean.tolist()),
        differing_cycles=int(differs.sum()),
        first_difference_s=float(np.asarray(times)[differs][0]) if differs.any() else None,
        wall_s=wall, replayed=replayed,
    )


def write_replay_log(path, run: Run, report: ReplayReport, config: Config) -> None:
    """The replayed cycles and the recorded events as a new log, on the recorded time line."""
    start_ns = run.start_epoch_ns
    metadata = {**run.metadata, "config": config.model_dump_json(), "controller": report.controller,
                "replay_of": report.source}
    replayed = iter(report.replayed)
    with Recorder(path, start_ns, metadata) as rec:
        for topic, message in run.messages:
            if topic == "/qtsd/cycle":
                message = next(replayed)
            elif topic != "/qtsd/event":
                continue
            rec.write(topic, message["t_s"], message)


def _ml_s(v: float) -> str:
    return f"{v * 1e6:.3g} ml/s"


def format_report(r: ReplayReport) -> str:
    lines = [f"replay of {r.source}: {r.cycles} cycles ({r.coasted} coasted, {r.resets} controller resets), "
             f"controller {r.controller}, {'the recorded' if r.same_config else 'another'} configuration, "
             f"{r.cycles_per_s:,.0f} cycles/s"]
    worst = max(r.max_abs_diff_m3s)
    if r.compared == 0:
        lines.append("  no cycle carried a controller command: nothing to compare")
    elif r.same_config:
        verdict = "reproduced" if r.reproduced else "NOT reproduced"
        lines.append(f"  determinism check: {verdict}: {r.compared - r.differing_cycles} of {r.compared} commands "
                     f"within {DETERMINISM_TOLERANCE_M3S:g} m^3/s, max difference {worst:.3g} m^3/s")
    else:
        lines.append(f"  {r.differing_cycles} of {r.compared} commands differ by more than "
                     f"{DETERMINISM_TOLERANCE_M3S:g} m^3/s" +
                     (f", the first at t = {r.first_difference_s:g} s" if r.first_difference_s is not None else ""))
        for i, pump in enumerate("AB"):
            lines.append(f"  pump {pump}: max |difference| {_ml_s(r.max_abs_diff_m3s[i])}, "
                         f"mean |difference| {_ml_s(r.mean_abs_diff_m3s[i])}, "
                         f"offset (mean new - recorded) {_ml_s(r.mean_diff_m3s[i])}")
    return "\n".join(lines)

