"""What an event says, besides its sentence: the payload of /qtsd/event as fields.

An event's ``detail`` is a sentence for a person; ``data`` (optional) holds the same facts
as fields a tool reads and a viewer shows, never JSON inside a string. In memory a payload
is a dict in the record's convention: flows as a list (pump A, pump B). In the log it is
an object whose every field is declared in ``DATA_SCHEMA``, which the JSON Schema parser of
Foxglove and Lichtblick accepts (see qtsd.recording.writer): one ``type`` per field, flows as an
object with one key per pump, an experiment's steps as an array of objects, a None left out.

qtsd 0.1.0 and the form-2 logs before ``data`` wrote the experiment's and the scenario's
payloads as JSON in ``detail``; ``payload`` reads both forms.
"""

from __future__ import annotations

import functools
import json
import math
from typing import get_args

from qtsd.record import NUM, PUMP_KEYS, SETPOINT, STR  # the keys and types of the cycle's form 2 too
from qtsd.safety.alarms import STATES as ALARM_STATES

# The payload fields that are a list in memory and an object per pump or level in the log.
VECTORS = {"flows_m3s": PUMP_KEYS, "setpoint_m": SETPOINT}

_FLOWS = {"type": "object", "description": "flow of each pump, m^3/s",
          "properties": {k: NUM for k in PUMP_KEYS}, "additionalProperties": False}
_STEP = {"type": "object", "description": "one step of an experiment: the pumps' flows, held for hold_s",
         "properties": {"flows_m3s": _FLOWS, "hold_s": NUM}, "additionalProperties": False}


def _whole(low: int, high: int | None = None) -> dict:
    # minimum >= 0: Lichtblick types it uint32, as Foxglove types every integer
    return {"type": "integer", "minimum": low, **({} if high is None else {"maximum": high})}


# Every field any event kind has: the union, so one schema serves the channel.
DATA_SCHEMA = {
    "type": "object",
    "description": "the event's facts as fields; which fields depends on the kind",
    "properties": {
        # experiments (qtsd ctl experiment, qtsd identify --rehearse)
        "name": STR,  # the experiment's name; a kind of qtsd.identify names what it identifies
        "steps": {"type": "array", "items": _STEP},  # experiment_start: the whole plan
        "step": _whole(0),  # experiment_step: its index in steps, from 0
        "flows_m3s": _FLOWS,
        "hold_s": NUM,
        "why": STR,  # experiment_end: complete, cancelled by a mode command, ...
        # scenario events (qtsd.scenario): which part, how much, how long
        "tank": _whole(1, 4),
        "channel": _whole(1, 4),
        "pump": _whole(1, 2),
        "area_m2": NUM,
        "bias_m": NUM,
        "duration_s": NUM,
        # an operator's command (qtsd ctl): setpoint, mode (with its flows_m3s) or reset (tank: 1 to 4)
        "command": STR,
        "setpoint_m": {"type": "object", "description": "setpoints of the controlled levels, m",
                       "properties": {k: NUM for k in SETPOINT}, "additionalProperties": False},
        "mode": STR,
        # an operator's model command (qtsd ctl model): the action, and the split and outlets a2, a4
        # before and after it (adopt, revert) with the adopted estimate's 95 % half-widths (adopt)
        "action": STR,
        "gamma_a_before": NUM,
        "gamma_b_before": NUM,
        "gamma_a": NUM,
        "gamma_b": NUM,
        "gamma_a_half_width": NUM,
        "gamma_b_half_width": NUM,
        "a2_before_m2": NUM,
        "a4_before_m2": NUM,
        "a2_m2": NUM,
        "a4_m2": NUM,
        "a2_half_width_m2": NUM,
        "a4_half_width_m2": NUM,
        # a stall of the loop (qtsd.runtime.runner): how long it was not running, that in plant
        # seconds at the speed, and how long the simulated plant waited for it (0: it ran on)
        "wall_s": NUM,
        "plant_s": NUM,
        "held_s": NUM,
        # an alarm's change of state (qtsd.safety.alarms), and the alarm an ack names (absent: all)
        "alarm": STR,
        "alarm_state": {"type": "string", "enum": list(ALARM_STATES)},
        # the simulated ADAM plant (qtsd plant)
        "port": STR,
        "late_replies_s": NUM,
        "late_module": STR,
        "over_range": STR,
    },
    "additionalProperties": False,
}
FIELDS = tuple(DATA_SCHEMA["properties"])

_PAYLOADS: dict[str, tuple[str, ...]] = {  # besides the scenario's events: see payloads()
    "experiment_start": ("name", "steps"),
    "experiment_step": ("name", "step", "flows_m3s", "hold_s"),
    "experiment_end": ("name", "why"),
    "faults_on": ("late_replies_s", "late_module", "over_range"),
    "command": ("command", "setpoint_m", "mode", "flows_m3s", "tank", "alarm", "action", "gamma_a_before",
                "gamma_b_before", "gamma_a", "gamma_b", "gamma_a_half_width", "gamma_b_half_width", "a2_before_m2",
                "a4_before_m2", "a2_m2", "a4_m2", "a2_half_width_m2", "a4_half_width_m2"),
    "stall": ("wall_s", "plant_s", "held_s"),
    **{kind: ("alarm", "alarm_state") for kind in ("alarm", "alarm_cleared", "alarm_acknowledged")},
    "stop": ("mode", "flows_m3s"),  # the daemon's stop: what it wrote to the pumps on the way out
}


@functools.cache
def scenario_fields() -> dict[str, tuple[str, ...]]:
    """Which fields each scenario event kind has: its model's fields but kind and at_s (qtsd.scenario).

    Read from the models when asked, not at import: the recorder's compaction child and the log readers
    import this module, and the scenario's models bring pydantic and the configuration (about 1.4 s).
    """
    from qtsd.scenario import Event as ScenarioEvent

    return {get_args(m.model_fields["kind"].annotation)[0]: tuple(f for f in m.model_fields if f not in ("kind", "at_s"))
            for m in get_args(get_args(ScenarioEvent)[0])}


@functools.cache
def payloads() -> dict[str, tuple[str, ...]]:
    """Which fields each kind with a payload has."""
    return {**_PAYLOADS, **scenario_fields()}


# The sentence of each scenario event, from its fields.
_SCENARIO_SENTENCES = {
    "outlet_area": "the outlet of T{tank} now has {area_m2:g} m2",
    "leak": "a leak of {area_m2:g} m2 opens from T{tank} to the reservoir",
    "sensor_open": "the transmitter of channel {channel} is open (0 mA) for {duration_s:g} s",
    "sensor_stuck": "the transmitter of channel {channel} holds its output for {duration_s:g} s",
    "sensor_bias": "the transmitter of channel {channel} reads {bias_m:g} m too high from now on",
    "pump_fail": "pump {pump} delivers no flow for {duration_s:g} s",
    "daq_error": "every read of the DAQ fails for {duration_s:g} s",
}
MAX_NUMBER = 1e10  # as a time of a run (qtsd.recording.reader.MAX_T_S): beyond it a number is not one of ours


def _ml_s(flows) -> str:
    return " and ".join(f"{q * 1e6:.4g}" for q in flows) + " ml/s"


def experiment_start(name: str, steps) -> tuple[str, dict]:
    """(detail, data) of an experiment's start; ``steps``: (flows_m3s, hold_s) of each step."""
    steps = [{"flows_m3s": list(f), "hold_s": h} for f, h in steps]
    total = sum(s["hold_s"] for s in steps)
    return (f"experiment {name}: {len(steps)} step{'s' if len(steps) != 1 else ''}, {total:g} s",
            {"name": name, "steps": steps})


def experiment_step(name: str, step: int, flows_m3s, hold_s: float) -> tuple[str, dict]:
    """(detail, data) of an experiment's step beginning: its flows and how long they are held."""
    return (f"experiment {name}, step {step}: pumps {_ml_s(flows_m3s)} for {hold_s:g} s",
            {"name": name, "step": step, "flows_m3s": list(flows_m3s), "hold_s": hold_s})


def experiment_end(name: str, why: str) -> tuple[str, dict]:
    """(detail, data) of an experiment ending, and why."""
    return f"experiment {name} ended: {why}", {"name": name, "why": why}


def model_command(action: str, said: str, before=None, after=None) -> tuple[str, dict]:
    """(detail, data) of an accepted ``model`` command: ``said`` is the controller's sentence (freeze,
    resume); ``before`` the (gamma_a, gamma_b, a2, a4) it left and ``after`` the adopted Advice (adopt,
    revert). The sentence names the outlets when they change."""
    data: dict = {"command": "model", "action": action}
    if after is None:
        return f"model {action}: {said}", data
    data.update(gamma_a_before=before[0], gamma_b_before=before[1], gamma_a=after.gamma_a, gamma_b=after.gamma_b)
    a2, a4 = after.outlet_areas_m2 if after.outlet_areas_m2 is not None else before[2:4]
    data.update(a2_before_m2=before[2], a4_before_m2=before[3], a2_m2=a2, a4_m2=a4)
    interval = ""
    if math.isfinite(after.half_width_a):
        data.update(gamma_a_half_width=after.half_width_a, gamma_b_half_width=after.half_width_b)
        interval = f" (+- {after.half_width_a:.3f}, +- {after.half_width_b:.3f}, 95 %)"
    outlets = ""
    if (a2, a4) != tuple(before[2:4]):
        outlets = f"; a2 {before[2] * 1e6:.3f} -> {a2 * 1e6:.3f}, a4 {before[3] * 1e6:.3f} -> {a4 * 1e6:.3f} mm^2"
    if after.outlet_half_widths_m2 is not None:  # an adoption of estimated outlets
        w2, w4 = after.outlet_half_widths_m2
        data.update(a2_half_width_m2=w2, a4_half_width_m2=w4)
        outlets += f" (+- {w2 * 1e6:.3f}, +- {w4 * 1e6:.3f} mm^2, 95 %)" if outlets else ""
    return (f"model {action}: the model's gamma_a {before[0]:.3f} -> {after.gamma_a:.3f}, gamma_b {before[1]:.3f} -> "
            f"{after.gamma_b:.3f}{interval}{outlets}" + (f"; {said}" if said else ""), data)


def command(cmd) -> tuple[str, dict]:
    """(detail, data) of an accepted operator command (qtsd.runtime.commands: setpoint, mode, reset, ack)."""
    if hasattr(cmd, "setpoint_m"):
        h2, h4 = cmd.setpoint_m
        return (f"setpoint h2 {h2 * 1e3:.4g} mm, h4 {h4 * 1e3:.4g} mm",
                {"command": "setpoint", "setpoint_m": list(cmd.setpoint_m)})
    if hasattr(cmd, "mode"):
        flows = list(cmd.flows_m3s) if cmd.flows_m3s is not None else None
        held = "" if cmd.mode != "manual" else \
            f", pumps {_ml_s(flows)}" if flows else ", holding the present flows"
        return f"mode {cmd.mode}{held}", {"command": "mode", "mode": cmd.mode, **({"flows_m3s": flows} if flows else {})}
    if hasattr(cmd, "alarm"):
        if cmd.alarm is None:
            return "acknowledge every unacknowledged alarm", {"command": "ack"}
        return f"acknowledge {cmd.alarm}", {"command": "ack", "alarm": cmd.alarm}
    if cmd.tank is None:
        return "reset every latched trip", {"command": "reset"}
    return f"reset {cmd.tank}", {"command": "reset", "tank": int(cmd.tank[1])}  # "T2": tank 2


def scenario_event(event) -> tuple[str, dict]:
    """(detail, data) of a scenario event (qtsd.scenario) as it happens."""
    data = event.model_dump(exclude={"kind", "at_s"})
    return _SCENARIO_SENTENCES[event.kind].format(**data), data


def to_logged(data: dict) -> dict:
    """The in-memory payload as the logged object: flows per pump, None left out, fields in schema order.

    ValueError for a field no kind has, or a number JSON cannot hold (the recorders drop such a message).
    """
    unknown = set(data) - set(FIELDS)
    if unknown:
        raise ValueError(f"event data has fields no event kind has: {', '.join(sorted(unknown))}")
    out = {}
    for key in FIELDS:
        value = data.get(key)
        if value is None:
            continue
        if key in VECTORS:
            value = _keyed(key, value)
        elif key == "steps":
            value = [{"flows_m3s": _keyed("flows_m3s", s["flows_m3s"]), "hold_s": _finite(s["hold_s"])} for s in value]
        elif isinstance(value, float):
            value = _finite(value)
        out[key] = value
    return out


def _finite(x: float) -> float:
    if not math.isfinite(x):
        raise ValueError(f"event data holds {x}, which JSON cannot hold")
    return x


def _keyed(key: str, values) -> dict:
    keys = VECTORS[key]
    if len(values) != len(keys):
        raise ValueError(f"event {key} {list(values)} is not one value for each of {', '.join(keys)}")
    return {k: _finite(v) for k, v in zip(keys, values)}


def from_logged(data):
    """The logged object as the in-memory payload (flows as lists). What does not have the logged
    shape is left as it is, for ``problem`` to name."""
    if not isinstance(data, dict):
        return data
    out = dict(data)
    for key in VECTORS:
        if key in data:
            out[key] = _listed(key, data[key])
    if isinstance(data.get("steps"), list):
        out["steps"] = [{**s, "flows_m3s": _listed("flows_m3s", s.get("flows_m3s"))} if isinstance(s, dict) else s
                        for s in data["steps"]]
    return out


def _listed(key: str, value):
    keys = VECTORS[key]
    if isinstance(value, dict) and set(value) == set(keys):
        return [value[k] for k in keys]
    if isinstance(value, list):  # the in-memory shape is not the logged one: a tuple, which problem() refuses
        return tuple(value)
    return value  # not the logged shape (or absent): left for problem() to name


def _number(x) -> bool:
    # comparisons, not float(): an int of 400 digits is valid JSON and must not raise OverflowError
    return type(x) in (int, float) and -MAX_NUMBER <= x <= MAX_NUMBER


def _vector_ok(key: str, values) -> bool:
    return type(values) is list and len(values) == len(VECTORS[key]) and all(map(_number, values))


def problem(data) -> str | None:
    """What is wrong with an in-memory payload read from a log (as from_logged gives it), or None."""
    if not isinstance(data, dict):
        return "is not an object"
    for key, value in data.items():
        schema = DATA_SCHEMA["properties"].get(key)
        if schema is None:
            return f"has the field {key!r}, which no event kind has"
        kind = schema["type"]
        if kind == "string" and not isinstance(value, str):
            return f"{key} is not a string"
        if kind == "number" and not _number(value):
            return f"{key} is not a number within ±{MAX_NUMBER:g}"
        top = schema.get("maximum", MAX_NUMBER)
        if kind == "integer" and not (type(value) is int and schema["minimum"] <= value <= top):
            return f"{key} is not a whole number from {schema['minimum']} to {top:g}"
        if key in VECTORS and not _vector_ok(key, value):
            return f"{key} is not an object of {' and '.join(VECTORS[key])} values"
        if key == "steps":
            if type(value) is not list:
                return "steps is not an array"
            for i, s in enumerate(value):
                if not (isinstance(s, dict) and set(s) == {"flows_m3s", "hold_s"} and _vector_ok("flows_m3s", s["flows_m3s"])
                        and _number(s["hold_s"])):
                    return f"steps[{i}] is not an object of flows_m3s (per pump) and hold_s"
    return None


def payload(event: dict) -> dict | None:
    """The payload of a read event (qtsd.recording.reader): its data, else (qtsd 0.1.0, and form-2 logs before data)
    the JSON object its detail held; None when it has neither."""
    data = event.get("data")
    if data is not None:
        return data
    detail = event.get("detail")
    if not isinstance(detail, str) or not detail.startswith("{"):
        return None
    try:
        old = json.loads(detail)
    except ValueError:
        return None
    return old if isinstance(old, dict) else None
