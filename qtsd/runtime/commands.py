"""The control protocol's requests, checked before anything reaches the loop.

Pure: a request (a dict from one JSON line) becomes a typed command or a
``ValueError`` whose message is the reply's ``error``.
"""

from __future__ import annotations

import math
import re
import reprlib
from dataclasses import dataclass

from qtsd.config import Config
from qtsd.mode import OPERATOR_MODES, Mode
from qtsd.plant.physics import setpoint_feasible, steady_state_levels
from qtsd.safety.layer import TANKS

MODES = tuple(OPERATOR_MODES)  # what an operator may ask for (qtsd.mode)
MAX_EXPERIMENT_STEPS = 100
MAX_HOLD_S = 86400.0
# An experiment's name goes into the log, the journal and every CSV export: letters, digits, "." "_" "-",
# the first a letter or a digit, so that no name is a spreadsheet formula, a second line or a CLI option.
NAME_RULE = "1-64 characters of A-Z a-z 0-9 . _ -, the first a letter or a digit"
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}")
MAX_ALARM_NAME = 64  # the longest alarm key is ~25 characters (sensor_out_of_range:h1)


@dataclass(frozen=True)
class Status:
    """``status``: the daemon's levels, setpoints, mode, alarms and trips."""

    pass


@dataclass(frozen=True)
class SetSetpoint:
    """``setpoint``: new levels for h2 and h4, already checked to be a feasible steady state."""

    setpoint_m: tuple[float, float]


@dataclass(frozen=True)
class SetMode:
    """``mode``: auto, manual (with flows, or holding the present ones) or safe."""

    mode: str
    flows_m3s: tuple[float, float] | None  # manual only; None = hold what the pumps get now (bumpless)
    warning: str | None = None


@dataclass(frozen=True)
class ResetTrip:
    """``reset``: an operator's reset of a latched high-high trip, of one tank or of all."""

    tank: str | None  # None: every latched trip


@dataclass(frozen=True)
class Acknowledge:
    """``ack``: an operator's acknowledgement of one alarm, or of every one that waits."""

    alarm: str | None  # None: every alarm that waits for an acknowledgement


@dataclass(frozen=True)
class Experiment:
    """Identification experiment: the pumps in manual through a list of (flows, hold) steps."""

    name: str
    steps: tuple[tuple[tuple[float, float], float], ...]


@dataclass(frozen=True)
class Model:
    """``model``: the operator's hands on model.adaptation: status, freeze, resume, adopt or revert."""

    action: str  # one of MODEL_ACTIONS


# status: the split and outlets in use, the estimate and its advice; freeze / resume: automatic adoption
# stops / starts again (the estimator runs on); adopt: the standing estimate now, if confident, within the
# bounds, away from the model and of the gain's sign; revert: back to the configured split and outlets
# (and, with model.adaptation = "adopt", frozen)
MODEL_ACTIONS = ("status", "freeze", "resume", "adopt", "revert")

COMMANDS = {
    "status": (),
    "setpoint": ("h2_m", "h4_m"),
    "mode": ("mode", "flows_m3s"),
    "reset": ("tank",),
    "ack": ("alarm",),
    "experiment": ("name", "steps"),
    "model": ("action",),
}


_SHOWN = reprlib.Repr()  # a bad value quoted in a reply: short, however long or deep the request's was
_SHOWN.maxstring = _SHOWN.maxother = 40
_SHOWN.maxlevel, _SHOWN.maxlist, _SHOWN.maxdict = 2, 3, 3


def shown(value) -> str:
    """A value of a request as an error message shows it: short, whatever its size."""
    if isinstance(value, int) and not isinstance(value, bool) and value.bit_length() > 128:
        return f"an integer of {int(value.bit_length() * math.log10(2)) + 1} digits"  # repr() refuses > 4300
    return _SHOWN.repr(value)


def _number(value, what: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"{what} must be a finite number, got {shown(value)}")
    try:
        number = float(value)
    except OverflowError:  # an int beyond a double (~1.8e308): "internal error: OverflowError" before
        number = math.inf
    if not math.isfinite(number):
        raise ValueError(f"{what} must be a finite number, got {shown(value)}")
    return number


def _pump_flows(value, config: Config, what: str = "flows_m3s") -> tuple[float, float]:
    if not isinstance(value, list) or len(value) != 2:
        raise ValueError(f"{what} must be [pump A, pump B] in m^3/s, got {shown(value)}")
    lim = config.limits
    flows = tuple(_number(q, f"{what}[{j}]") for j, q in enumerate(value))
    for j, q in enumerate(flows):
        if q != 0.0 and not lim.flow_min_m3s <= q <= lim.flow_max_m3s:
            raise ValueError(f"{what}[{j}] = {q:g} m^3/s: a pump runs at 0 (off) or within "
                             f"[{lim.flow_min_m3s:g}, {lim.flow_max_m3s:g}] m^3/s")
    return flows  # type: ignore[return-value]


def overflow_warning(flows_m3s, config: Config) -> str | None:
    """Say so when holding these flows would take a tank above its trip level (the trip will act)."""
    levels = steady_state_levels(flows_m3s, config.model.tanks())
    over = [f"{TANKS[i]} ({h:.3f} m)" for i, h in enumerate(levels) if h >= config.safety.trip_level_m[i]]
    if over:
        return f"held long enough these flows fill {', '.join(over)} past the trip level: the high-high trip will stop the pumps"
    return None


def _name_fault(name) -> str:
    if not isinstance(name, str):
        return "not a string"
    if not 0 < len(name) <= 64:
        return f"{len(name)} characters"
    bad = next((i for i, c in enumerate(name) if not _NAME.fullmatch(c if i == 0 else "a" + c)), 0)
    return f"character {bad + 1} is {name[bad]!r}"


def parse(request: dict, config: Config):
    """The typed command of a control-socket request, or ValueError naming what is wrong with it."""
    cmd = request.get("cmd")
    if not isinstance(cmd, str) or cmd not in COMMANDS:
        raise ValueError(f"unknown cmd {shown(cmd)}: expected one of {', '.join(COMMANDS)}")
    unknown = sorted(set(request) - {"cmd", *COMMANDS[cmd]})
    if unknown:
        raise ValueError(f"{cmd}: unknown key(s) {', '.join(shown(k) for k in unknown[:5])}")
    if cmd == "status":
        return Status()
    if cmd == "setpoint":
        for key in ("h2_m", "h4_m"):
            if key not in request:
                raise ValueError(f"setpoint: missing {key}")
        sp = (_number(request["h2_m"], "h2_m"), _number(request["h4_m"], "h4_m"))
        why = setpoint_feasible(sp[0], sp[1], config.model.tanks(), config)
        if why is not None:
            raise ValueError(f"setpoint h2={sp[0]:g} m, h4={sp[1]:g} m refused: {why}")
        return SetSetpoint(sp)
    if cmd == "mode":
        mode = request.get("mode")
        if mode not in MODES:
            raise ValueError(f"mode must be one of {', '.join(MODES)}, got {shown(mode)}")
        if "flows_m3s" in request and mode != Mode.MANUAL:
            raise ValueError("flows_m3s goes with mode manual only")
        # absent: hold what the pumps get now; an explicit null is a mistake, not a request to hold
        flows = _pump_flows(request["flows_m3s"], config) if "flows_m3s" in request else None
        return SetMode(mode, flows, overflow_warning(flows, config) if flows else None)
    if cmd == "reset":
        tank = request.get("tank")
        if "tank" in request and tank not in TANKS:
            raise ValueError(f"reset: tank must be one of {', '.join(TANKS)} (or absent for all), got {shown(tank)}")
        return ResetTrip(tank)
    if cmd == "ack":
        alarm = request.get("alarm")
        if "alarm" in request and not (isinstance(alarm, str) and 0 < len(alarm) <= MAX_ALARM_NAME):
            raise ValueError(f"ack: alarm must be an alarm's name (as qtsd ctl status lists it) or \"all\", "
                             f"got {shown(alarm)}")
        return Acknowledge(None if alarm in (None, "all") else alarm)
    if cmd == "model":
        return _model(request, config)
    name, steps = request.get("name"), request.get("steps")
    if not isinstance(name, str) or not _NAME.fullmatch(name):
        raise ValueError(f"experiment: name {shown(name)} refused: {_name_fault(name)}; a name is {NAME_RULE}")
    if not isinstance(steps, list) or not 0 < len(steps) <= MAX_EXPERIMENT_STEPS:
        raise ValueError(f"experiment: steps must be a list of 1-{MAX_EXPERIMENT_STEPS} "
                         "{\"flows_m3s\": [A, B], \"hold_s\": s} objects")
    parsed = []
    for n, step in enumerate(steps):
        if not isinstance(step, dict) or set(step) != {"flows_m3s", "hold_s"}:
            raise ValueError(f"experiment: step {n} must be {{\"flows_m3s\": [A, B], \"hold_s\": s}}, got {shown(step)}")
        hold = _number(step["hold_s"], f"step {n} hold_s")
        if not 0 < hold <= MAX_HOLD_S:
            raise ValueError(f"experiment: step {n} hold_s must be in (0, {MAX_HOLD_S:g}] s, got {hold:g}")
        parsed.append((_pump_flows(step["flows_m3s"], config, f"step {n} flows_m3s"), hold))
    return Experiment(name, tuple(parsed))


def _model(request: dict, config: Config) -> Model:
    """A ``model`` request, refused when this daemon's controller estimates nothing."""
    action = request.get("action")
    if action not in MODEL_ACTIONS:
        raise ValueError(f"model: action must be one of {', '.join(MODEL_ACTIONS)}, got {shown(action)}")
    if config.controller.kind != "mpc":
        raise ValueError(f"model {action} refused: controller.kind is {config.controller.kind!r}; the LQR estimates "
                         "nothing and has no model to adapt")
    if config.model.adaptation == "off":
        raise ValueError(f'model {action} refused: model.adaptation is "off": nothing is estimated and the model keeps '
                         f"the configured split gamma_a {config.model.gamma_a:g}, gamma_b {config.model.gamma_b:g} "
                         '(set model.adaptation = "advise" or "adopt" and restart)')
    return Model(action)
