"""`qtsd replay`: the estimator, target and MPC run again on the recorded measurements.

Each /qtsd/cycle record is fed to a fresh controller in log order, as the
loop fed it: a cycle whose read failed (``qp_status`` "not_run") coasts the
observer; any other steps it with the levels the estimator was fed
(``estimator_levels_m``: NaN where the safety layer did not trust a channel;
``levels_m`` in logs older than that field) and the setpoint. Either way the
controller is told the flows the pumps got the cycle before (the previous
record's ``pump_flow_m3s``; None when it is missing or failed, and for the
first cycle). A record with ``estimator_restarted`` (a channel trusted again after a loss) restarts those
tanks' estimates from the measurement in that step, as the loop did. A record with
``controller_reset`` resets it after that cycle,
as the loop did; in a log without that field, a ``controller_reset`` event
resets it before the next cycle. An operator's model command (a ``command`` event whose ``command`` is
``model``: freeze, resume, adopt, revert) is given to the controller where the log has it, between the
cycle before and the cycle after, as the daemon served it; an adopt whose estimate the replayed controller
would not make is named (``model_refusals``) and the adopted split and outlets its event gives are taken. With
the recorded configuration this is a determinism check: every command must come back within
``DETERMINISM_TOLERANCE_M3S``.

A log need not begin where its run began: a later file of a rotated run, a
run whose first files retention deleted, a killed file's remains. Its first
cycle's step then depends on cycles it does not hold, so that record is not
compared: the controller starts from the state it carries (``estimate_m``,
``disturbance_m``, ``controller_flows_m3s``, ``setpoint_m``) and is checked
from the next cycle on. A gap in the middle (a full disk, a corrupt chunk, a
file of the run that is not there: ``Run.losses`` says where) is reported as
a gap and crossed the same way; it is not a difference. With model.adaptation the state includes the
model in use (``model_gamma``, ``model_outlets_m2``) and the freeze (``adaptation_frozen``); the
estimator's window is in no record, so from a resume on the model follows the log's (``follow_log``):
each adoption where the records show it, at the work between the two cycles (docs/adaptation.md, "Replay").
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np

from qtsd.config import Config
from qtsd.control import build_controller
from qtsd.recording.reader import Run
from qtsd.recording.writer import Recorder
from qtsd.runtime.events import payload

DETERMINISM_TOLERANCE_M3S = 1e-9  # the bound; PIQP at its tolerances repeats to ~1e-15


@dataclass
class ReplayReport:
    """What a replay found: how many commands were compared, and how far they differ from the log's."""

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
    started_from_s: float | None = None  # t_s of the record whose state the replay started from (None: the run's start)
    # (after t_s, resumed at t_s, cycles missing, why)
    gaps: list[tuple[float, float, int, str]] = field(default_factory=list)
    replayed: list[dict] = field(repr=False, default_factory=list)  # the cycle records as the replay made them
    model_commands: int = 0  # the operator's model commands given to the controller again
    # (t_s, action, why) of each the replayed controller refused though the daemon had accepted it (a refused
    # adopt then takes the log's adopted split and outlets), and each adopt its estimate made otherwise
    model_refusals: list[tuple[float, str, str]] = field(default_factory=list)

    @property
    def reproduced(self) -> bool:
        return self.compared > 0 and self.differing_cycles == 0 and not self.model_refusals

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
    out.update(result.record(), compute_s=compute_s)
    return out


def _begins_the_run(record: dict, started: bool, period_s: float) -> bool:
    """Whether a log's first cycle is its run's first: the daemon's cycle 0; without cycle numbers
    (a dry run), one after a start event or at t = 0."""
    if "cycle" in record:
        return record["cycle"] == 0
    return started or record["t_s"] < 0.5 * period_s


def _gap(previous: dict, record: dict, period_s: float, losses) -> tuple[int, str] | None:
    """(cycles missing, why) when the log lost cycles between two consecutive records, else None.

    The log says so (a span it could not read, a file of the run that is not there). Without
    cycle numbers (a dry run, which never skips a period) a jump in t_s says so too. The
    daemon's cycle numbers alone do not: it skips the numbers of periods it missed, and its
    controller stepped once per cycle all the same.
    """
    for span in losses:
        if span.kind == "summary" or span.missing_cycles == 0:
            continue
        if (span.after_t_s is None or span.after_t_s < record["t_s"]) and \
                (span.before_t_s is None or span.before_t_s > previous["t_s"]):
            if isinstance(previous.get("cycle"), int) and isinstance(record.get("cycle"), int):
                return max(0, record["cycle"] - previous["cycle"] - 1), span.why
            return max(0, round((record["t_s"] - previous["t_s"]) / period_s) - 1), span.why
    if "cycle" not in record and record["t_s"] - previous["t_s"] > 1.5 * period_s:
        return round((record["t_s"] - previous["t_s"]) / period_s) - 1, "the log has no cycles in between"
    return None


def _restarted(record: dict) -> tuple[bool, ...] | None:
    """Per tank, whether the loop restarted its estimate from the measurement in this cycle (a channel
    trusted again after a loss; the record's ``estimator_restarted``, e.g. "h2"; older logs: none)."""
    named = record.get("estimator_restarted")
    if not isinstance(named, str) or not named:
        return None
    names = named.split(",")
    return tuple(f"h{i}" in names for i in range(1, 5))


def _finite_list(value) -> bool:
    return isinstance(value, list) and all(isinstance(v, (int, float)) and math.isfinite(v) for v in value)


def _state_of(record: dict):
    """What a record says the controller stood at after it, or None when it does not say."""
    keys = ("estimate_m", "disturbance_m", "controller_flows_m3s", "setpoint_m")
    if record.get("qp_status") == "not_run" or any(not isinstance(record.get(k), list) for k in keys):
        return None
    values = [np.asarray(record[k], dtype=float) for k in keys]
    # The output disturbance (issue 12) is in logs of 0.2 on; an older log's controller had none.
    output = record.get("output_disturbance_m")
    output = np.asarray(output, dtype=float) if isinstance(output, list) else np.zeros(4)
    if not all(np.all(np.isfinite(v)) for v in (*values, output)):
        return None
    # where its model was linearised (model.linearisation = "target"; older logs: not said)
    operating = record.get("operating_flows_m3s")
    target = record.get("target_levels_m")
    frozen = record.get("adaptation_frozen")
    return values, {"output_disturbance_m": output,
                    "operating_flows_m3s": operating if isinstance(operating, list) else None,
                    "target_levels_m": target if _finite_list(target) else None,
                    **_logged_model(record),
                    # with model.adaptation: frozen or not (older logs: not said)
                    **({"adaptation_frozen": frozen} if isinstance(frozen, bool) else {})}


def _logged_model(record: dict) -> dict:
    """The split and outlets of the model that computed a record (model.adaptation; {}: not said), as
    resume_from and follow_log take them."""
    gamma, outlets = record.get("model_gamma"), record.get("model_outlets_m2")
    if not (_finite_list(gamma) and len(gamma) == 2):
        return {}
    return {"model_gamma": gamma, "model_outlets_m2": outlets if _finite_list(outlets) and len(outlets) == 2 else None}


def _models_after(messages) -> list[dict]:
    """Per cycle record, in order: the model the daemon's controller had after the work between that
    cycle and the next (an automatic adoption's), as the log says it: the split and outlets before the
    first operator's adopt or revert between the two, else those of the next record ({}: not said)."""
    after: list[dict] = []
    upcoming: dict = {}
    for topic, message in reversed(messages):
        if topic == "/qtsd/cycle":
            after.append(upcoming)
            upcoming = _logged_model(message)
        elif topic == "/qtsd/event" and message.get("kind") == "command":
            data = payload(message) or {}
            if data.get("command") == "model" and data.get("action") in ("adopt", "revert") \
                    and "gamma_a_before" in data:
                outlets = [data.get("a2_before_m2"), data.get("a4_before_m2")]
                upcoming = {"model_gamma": [data["gamma_a_before"], data["gamma_b_before"]],
                            "model_outlets_m2": outlets if _finite_list(outlets) else None}
    after.reverse()
    return after


class _Replay:
    """The controller run again over a log's records in order, and what it takes to compare the commands."""

    def __init__(self, controller, period_s: float, losses, models_after: list[dict] | None = None):
        self.controller, self.period_s, self.losses = controller, period_s, losses
        self.models_after = models_after or []  # per cycle record: the log's model after it (_models_after)
        self.following = False  # resumed from a record: the model is the log's from then on (follow_log)
        self._index = -1  # the cycle record being replayed
        self.previous = None
        self.replayed, self.diffs, self.times = [], [], []
        self.coasted = self.resets = 0
        self.flagged = False  # the records carry controller_reset themselves
        self.started_event = False  # a start event came before the first cycle: the log begins at the run's start
        self.need_state = False  # the next record's step depends on cycles the log does not hold
        self.started_from = None
        self.gaps = []
        self.model_commands = 0
        self.model_refusals: list[tuple[float, str, str]] = []

    def event(self, message: dict) -> None:
        if message.get("kind") == "start":
            self.started_event = True
        if message.get("kind") == "command":
            self._model_command(message)
        if message.get("kind") == "controller_reset" and not self.flagged:
            self.controller.reset()
            self.resets += 1

    def _model_command(self, message: dict) -> None:
        """An operator's model command, given to the controller as the daemon gave it (between cycles)."""
        data = payload(message) or {}
        action = data.get("action")
        if data.get("command") != "model" or action not in ("freeze", "resume", "adopt", "revert"):
            return
        c = self.controller
        self.model_commands += 1
        t_s = message.get("t_s", math.nan)
        try:
            if not hasattr(c, "adopt_now"):
                raise ValueError("this controller has no model to adapt")
            if action in ("freeze", "resume"):
                c.freeze_adaptation(action == "freeze")
            elif action == "adopt":
                self._adopt(c, data, t_s)
            else:
                c.revert_model()
        except ValueError as e:
            self.model_refusals.append((t_s, action, str(e)))

    def _adopt(self, c, data: dict, t_s: float) -> None:
        """The operator's adopt: the replay's own estimate, which must be the log's; after a resume (the
        estimator has not the daemon's window), or when it is refused or other, the log's adopted split and
        outlets, so that the commands after it are compared on the daemon's model."""
        logged = _adopted_in(data)
        if not self.following:
            try:
                _, advice = c.adopt_now()
            except ValueError as e:
                if logged is None:
                    raise
                self.model_refusals.append((t_s, "adopt", f"{e}; the log's adoption taken"))
            else:
                if logged is None or _same_model(advice, logged):
                    return
                self.model_refusals.append((t_s, "adopt", f"the replay's estimate adopted gamma_a {advice.gamma_a:.6f}, "
                                                          f"gamma_b {advice.gamma_b:.6f}, not the log's "
                                                          f"{logged['gamma'][0]:.6f}, {logged['gamma'][1]:.6f}"))
                return
        if logged is None:
            raise ValueError("the log's model adopt names no split: a replay that resumed cannot give it again")
        c.adopt_logged(logged["gamma"], logged["outlets"], logged["half_widths"], logged["outlet_half_widths"])

    def cycle(self, message: dict) -> None:
        self._index += 1
        previous = self.previous
        if previous is None and not _begins_the_run(message, self.started_event, self.period_s):
            self.need_state = True
        elif previous is not None and (gap := _gap(previous, message, self.period_s, self.losses)):
            self.gaps.append((previous["t_s"], message["t_s"], *gap))
            self.need_state = True
        if self.need_state:
            self._resume(message)
            return
        self._step(message)
        if "controller_reset" in message:
            self.flagged = True
            if message["controller_reset"]:
                self.controller.reset()
                self.resets += 1
        self._follow()
        self.controller.between_cycles()  # where the runner ran it: after the cycle, outside its compute_s
        self.previous = message

    def _follow(self) -> None:
        """After a resume: the model the log says the daemon's had after this cycle's work between cycles,
        owed to that work (an automatic adoption the replay's estimator, its window not the daemon's, cannot
        decide as the daemon's did)."""
        if self.following and hasattr(self.controller, "follow_log") and self._index < len(self.models_after):
            model = self.models_after[self._index]
            self.controller.follow_log(model.get("model_gamma"), model.get("model_outlets_m2"))

    def _resume(self, message: dict) -> None:
        """A record whose step needed what the log lost: kept as recorded, its state resumed when it has one."""
        state = _state_of(message)
        self.replayed.append(dict(message))  # not compared
        if state is not None:
            positional, keywords = state
            self.controller.resume_from(*positional, **keywords)
            self.need_state = False
            self.following = True
            self._follow()  # the work between this cycle and the next runs at the next step
            if self.started_from is None and not self.gaps:
                self.started_from = message["t_s"]
        self.previous = message
        if message.get("controller_reset"):
            self.controller.reset()
            self.need_state = False
        if "controller_reset" in message:
            self.flagged = True

    def _step(self, message: dict) -> None:
        """The controller's step on the record's measurement, compared with the recorded command."""
        # the record says what the controller was told; older logs: the previous record's flows
        applied = _applied(message["previous_flows_m3s"]) if "previous_flows_m3s" in message else \
            _previous_flows(self.previous)
        if message.get("qp_status") == "not_run":
            self.controller.coast(applied)
            self.coasted += 1
            self.replayed.append(dict(message))
            return
        t0 = time.perf_counter()
        result = self.controller.step(message.get("estimator_levels_m", message["levels_m"]), message["setpoint_m"],
                                      applied, _restarted(message))
        self.replayed.append(_replayed_record(message, result, time.perf_counter() - t0))
        recorded = message.get("controller_flows_m3s")
        if recorded is not None:
            self.diffs.append(np.asarray(result.flows_m3s, dtype=float) - np.asarray(recorded, dtype=float))
            self.times.append(message["t_s"])

    def report(self, source: str, same: bool, kind: str, wall_s: float) -> ReplayReport:
        d = np.array(self.diffs).reshape(-1, 2)
        differs = np.any(np.abs(d) > DETERMINISM_TOLERANCE_M3S, axis=1)
        if len(d):
            max_abs, mean_abs, mean = np.abs(d).max(axis=0), np.abs(d).mean(axis=0), d.mean(axis=0)
        else:
            max_abs = mean_abs = mean = np.zeros(2)
        return ReplayReport(
            source=source, same_config=same, controller=kind, cycles=len(self.replayed), compared=len(d),
            coasted=self.coasted, resets=self.resets, max_abs_diff_m3s=tuple(max_abs.tolist()),
            mean_abs_diff_m3s=tuple(mean_abs.tolist()), mean_diff_m3s=tuple(mean.tolist()),
            differing_cycles=int(differs.sum()),
            first_difference_s=float(np.asarray(self.times)[differs][0]) if differs.any() else None,
            wall_s=wall_s, replayed=self.replayed, started_from_s=self.started_from, gaps=self.gaps,
            model_commands=self.model_commands, model_refusals=self.model_refusals,
        )


def replay(run: Run, config: Config | None = None, source: str = "") -> ReplayReport:
    """Replay ``run`` with ``config`` (None: the recorded configuration)."""
    same = config is None or config == run.config
    config = config or run.config
    kind = run.controller if same else config.controller.kind
    replaying = _Replay(build_controller(config, kind), run.config.controller.period_s, run.losses,
                        _models_after(run.messages))
    started = time.perf_counter()
    for topic, message in run.messages:
        if topic == "/qtsd/event":
            replaying.event(message)
        elif topic == "/qtsd/cycle":
            replaying.cycle(message)
    return replaying.report(source, same, kind, time.perf_counter() - started)


def _adopted_in(data: dict) -> dict | None:
    """The split, outlets and intervals a model adopt event says were adopted (None: it does not say)."""
    gamma = [data.get("gamma_a"), data.get("gamma_b")]
    if not _finite_list(gamma):
        return None
    outlets = [data.get("a2_m2"), data.get("a4_m2")]
    widths = [data.get("gamma_a_half_width", math.nan), data.get("gamma_b_half_width", math.nan)]
    outlet_widths = [data.get("a2_half_width_m2"), data.get("a4_half_width_m2")]
    return {"gamma": gamma, "outlets": outlets if _finite_list(outlets) else None, "half_widths": tuple(widths),
            "outlet_half_widths": tuple(outlet_widths) if _finite_list(outlet_widths) else None}


ADOPTION_TOLERANCE = 1e-6  # relative; the estimator's levels, kept to 1e-10 m (qtsd.record), move its estimate ~1e-8


def _same_model(advice, logged: dict) -> bool:
    """The replay's adoption is the log's: the same split and outlets to ADOPTION_TOLERANCE of each (the
    estimator ran on the levels as the log keeps them, to 1e-10 m: on the Table II run its split came back
    1e-8 of itself off the daemon's, tests/runtime/test_model_commands.py)."""
    ours = [advice.gamma_a, advice.gamma_b, *(advice.outlet_areas_m2 or ())]
    theirs = [*logged["gamma"], *((logged["outlets"] or ()) if advice.outlet_areas_m2 is not None else ())]
    return len(ours) == len(theirs) and all(math.isclose(a, b, rel_tol=ADOPTION_TOLERANCE) for a, b in zip(ours, theirs))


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
    if r.started_from_s is not None:
        lines.append(f"  the log does not begin at its run's start: replayed from the state recorded at "
                     f"t = {r.started_from_s:g} s")
    for after_s, resumed_s, missing, why in r.gaps:
        lines.append(f"  gap: {missing} cycles missing after t = {after_s:g} s ({why}); resumed from the state "
                     f"recorded at t = {resumed_s:g} s, not compared")
    if r.model_commands:
        lines.append(f"  {r.model_commands} operator model command(s) given to the controller again")
    for t_s, action, why in r.model_refusals:
        lines.append(f"  model {action} at t = {t_s:g} s: accepted by the daemon, refused in the replay ({why})")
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

