"""The operator's state machine: mode, setpoint, manual flows, experiments, trip resets, alarm acks and
the model's adaptation (``model``: handed to the controller, whose state it is).

Pure: no clock of its own and no I/O. A request (one JSON line of the control
socket, as a dict) becomes a reply; what the operator asked for is read by
the runner each cycle (``command``), and an experiment moves on to its next
step when the runner calls ``advance`` with the cycle's time. Events go to
``emit(kind, detail, t_s, data)``; a command's event is stamped ``now_s()``.
"""

from __future__ import annotations

import math
from typing import Callable

from qtsd.runtime import commands, events
from qtsd.config import Config
from qtsd.mode import Mode
from qtsd.safety import explain
from qtsd.safety.layer import PUMPS, SafetyLayer

Emit = Callable[..., None]  # emit(kind, detail, t_s=None, data=None)


class Operator:
    """What the operator asked for (mode, setpoint, manual flows, an experiment), and the replies (see the module)."""

    def __init__(self, config: Config, safety: SafetyLayer, emit: Emit, now_s: Callable[[], float],
                 applied_flows: Callable[[], tuple[float, float] | None] = lambda: None,
                 setpoint_m: tuple[float, float] | None = None,
                 schedule: Callable[[float], tuple[float, float]] | None = None, controller=None):
        self.config = config
        self.safety = safety
        self.emit = emit
        self.now_s = now_s
        self.applied_flows = applied_flows  # what the pumps get now: a bumpless switch to manual holds it
        self.setpoint_m = tuple(setpoint_m) if setpoint_m is not None else _initial_setpoint(config)
        self.mode = Mode.AUTO
        self.manual_flows_m3s: tuple[float, float] | None = None
        self.experiment: commands.Experiment | None = None
        self._step = -1
        self._step_ends_s = 0.0
        self.t_s = 0.0  # the last cycle's time
        self.schedule = schedule  # a dry run's setpoints, by plant time (the scenario's [[setpoint]] list)
        self.controller = controller  # the model commands' (qtsd.control.controller.OffsetFreeMpc); None: refused

    # -- what the runner reads -------------------------------------------------

    def command(self) -> tuple[tuple[float, float], Mode, tuple[float, float] | None]:
        """(setpoint, mode, manual flows) for this cycle."""
        return self.setpoint_m, self.mode, self.manual_flows_m3s

    def advance(self, t_s: float) -> None:
        """The cycle at t_s begins: an experiment whose step has ended moves on (or ends)."""
        self.t_s = t_s
        if self.schedule is not None:
            self.setpoint_m = self.schedule(t_s)
        ex = self.experiment
        if ex is None or t_s < self._step_ends_s:
            return
        self._step += 1
        if self._step >= len(ex.steps):
            self.end_experiment("complete", t_s)
            return
        flows, hold = ex.steps[self._step]
        self.manual_flows_m3s, self._step_ends_s = flows, t_s + hold
        sentence, data = events.experiment_step(ex.name, self._step, flows, hold)
        self.emit("experiment_step", sentence, t_s, data=data)

    # -- requests --------------------------------------------------------------

    def handle(self, request: dict, status: Callable[[], dict] | None = None) -> dict:
        """The reply to one request; ``status`` answers a status request (default: the operator's part)."""
        try:
            cmd = commands.parse(request, self.config)
        except ValueError as e:
            return {"ok": False, "error": str(e)}
        if isinstance(cmd, commands.Status):
            return (status or self.status)()
        if isinstance(cmd, commands.SetSetpoint):
            self.setpoint_m = cmd.setpoint_m
            sentence, data = events.command(cmd)
            self.emit("command", sentence, data=data)
            return {"ok": True, "setpoint_m": list(cmd.setpoint_m)}
        if isinstance(cmd, commands.SetMode):
            cancelled = self.end_experiment("cancelled by a mode command")
            reply = self.set_mode(Mode(cmd.mode), cmd.flows_m3s)
            sentence, data = events.command(cmd)
            self.emit("command", sentence, data=data)
            if cancelled:
                reply["cancelled"] = cancelled
            if cmd.warning:
                reply["warning"] = cmd.warning
            return reply
        if isinstance(cmd, commands.Acknowledge):
            return self.acknowledge(cmd)
        if isinstance(cmd, commands.Model):
            return self.model(cmd.action)
        if isinstance(cmd, commands.ResetTrip):
            try:
                done = self.safety.reset_trip(cmd.tank)  # judged on the levels the last cycle judged trips on
            except ValueError as e:
                return {"ok": False, "error": str(e)}
            sentence, data = events.command(cmd)
            self.emit("command", sentence, data=data)
            return {"ok": True, "done": done}
        replaced = self.start_experiment(cmd)
        reply = {"ok": True, "experiment": cmd.name, "steps": len(cmd.steps),
                 "duration_s": sum(h for _, h in cmd.steps)}
        if replaced:
            reply["cancelled"] = replaced
        overridden = self._overridden()
        return {**reply, "overridden": overridden} if overridden else reply

    def acknowledge(self, cmd: commands.Acknowledge) -> dict:
        """The operator has seen the alarm (or all): the command and each alarm's change are events now."""
        try:
            changes = self.safety.acknowledge(cmd.alarm)
        except ValueError as e:
            return {"ok": False, "error": str(e)}
        sentence, data = events.command(cmd)
        self.emit("command", sentence, data=data)
        for e in changes:
            self.emit(*e, data=e.data)
        done = [e.data["alarm"] for e in changes]
        return {"ok": True, "acknowledged": done,
                **({} if done else {"note": "no alarm was waiting for an acknowledgement"})}

    def model(self, action: str) -> dict:
        """``model``: the controller's adaptation as it stands (status) or changed (freeze, resume, adopt,
        revert; each an event with the split before and after). The controller refuses with a sentence."""
        c = self.controller
        if c is None or not hasattr(c, "adaptation_status"):
            return {"ok": False, "error": f"model {action} refused: this controller has no model to adapt"}
        try:
            if action == "status":
                return {"ok": True, **c.adaptation_status()}
            if action in ("freeze", "resume"):
                said, before, after = c.freeze_adaptation(action == "freeze"), None, None
            else:
                before, after = c.adopt_now() if action == "adopt" else c.revert_model()
                said = "automatic adoption frozen (qtsd ctl model resume)" if (
                    action == "revert" and self.config.model.adaptation == "adopt") else ""
        except ValueError as e:
            return {"ok": False, "error": str(e)}
        sentence, data = events.model_command(action, said, before, after)
        self.emit("command", sentence, data=data)
        return {"ok": True, "done": sentence, **c.adaptation_status()}

    def start_experiment(self, ex: commands.Experiment) -> str | None:
        """Manual mode through the experiment's steps; the first begins with the next cycle. Returns what
        was said of an experiment it replaced (None: none ran)."""
        replaced = self.end_experiment("replaced by a new experiment")
        self.experiment, self._step, self._step_ends_s = ex, -1, self.t_s
        self.set_mode(Mode.MANUAL, ex.steps[0][0])
        sentence, data = events.experiment_start(ex.name, ex.steps)
        self.emit("experiment_start", sentence, data=data)
        return replaced

    def set_mode(self, mode: Mode, flows) -> dict:
        """Switch to ``mode``; manual without flows holds what the pumps get now (bumpless). The reply."""
        if mode == Mode.MANUAL and flows is None:  # bumpless: hold what the pumps get now
            applied = self.applied_flows()
            flows = tuple(applied) if applied and all(map(math.isfinite, applied)) else tuple(
                self.config.safety.safe_flows_m3s)
        self.mode = mode
        self.manual_flows_m3s = flows if mode == Mode.MANUAL else None
        reply = {"ok": True, "mode": mode, "flows_m3s": list(flows) if flows else None}
        overridden = self._overridden() if mode != Mode.SAFE else None
        return {**reply, "overridden": overridden} if overridden else reply

    def _overridden(self) -> str | None:
        """What the latched trips do to the operator's pumps (a trip outranks manual and auto flows)."""
        m = self.config.model
        stopped = explain.stopped_by_trips(self.safety.trip_names(), m.gamma_a, m.gamma_b)
        if not stopped:
            return None
        return "; ".join(f"pump {PUMPS[j]} stays stopped by {', '.join(trips)} until the trip is reset (qtsd ctl reset)"
                         for j, trips in sorted(stopped.items()))

    def end_experiment(self, why: str, t_s: float | None = None) -> str | None:
        """End the running experiment (its event says why); returns that sentence, None if none ran."""
        if self.experiment is None:
            return None
        ex, step = self.experiment, max(self._step, 0)
        sentence, data = events.experiment_end(ex.name, why)
        self.emit("experiment_end", sentence, t_s, data=data)
        self.experiment = None  # the pumps stay in manual at the last step's flows
        return f"experiment {ex.name} {why} at step {step + 1} of {len(ex.steps)}"

    def status(self) -> dict:
        """The operator's part of the status reply: mode, setpoint, alarms, trips, experiment."""
        return {
            "ok": True, "mode": self.mode, "t_s": self.t_s, "setpoint_m": list(self.setpoint_m),
            "manual_flows_m3s": list(self.manual_flows_m3s or []) or None,
            "alarms": dict(self.safety.alarms), "trips": self.safety.trip_names(),
            "alarm_list": self.safety.register.listed(),  # unacknowledged first, cleared ones too
            "experiment": self.experiment.name if self.experiment else None,
        }


def _initial_setpoint(config: Config) -> tuple[float, float]:
    initial = config.service.initial_setpoint_m
    if initial:
        return tuple(initial)
    from qtsd.control import build_linear_model  # the operating point the controller is linearised at

    ops = build_linear_model(config).operating_levels_m
    return float(ops[1]), float(ops[3])
