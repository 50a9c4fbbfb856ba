"""MkDocs hook: the configuration reference and the log contract, generated from the code at build time.

A page holds a marker (``<!-- qtsd:config-reference -->``, ``<!-- qtsd:log-fields -->``,
``<!-- qtsd:scenario-reference -->``) and the hook
puts the tables in its place, so the pages cannot drift from qtsd.config's pydantic models and the
recorder's channels and qtsd.scenario's models. Units come from the key's name (the project's rule: the unit is in the name);
a name with no unit rule, or a key with no description in descriptions.toml, is a warning, which
``mkdocs build --strict`` turns into a failed build. A plain hook and not mkdocs-gen-files: the
tables go inside hand-written pages, and a hook needs no further dependency.
"""

from __future__ import annotations

import logging
import tomllib
import types
import typing
from pathlib import Path

import annotated_types
from pydantic import BaseModel

log = logging.getLogger("mkdocs.plugins.qtsd")
DESCRIPTIONS = tomllib.loads((Path(__file__).with_name("descriptions.toml")).read_text())

# The unit of a name, from its suffix: the longest suffix that matches wins (_m3s before _s).
UNIT_SUFFIXES = {
    "_m_s2": "m/s²", "_m2": "m²", "_m3s": "m³/s", "_per_m": "1/m", "_ma_to_m": "m (of mA)", "_m": "m",
    "_s": "s", "_v": "V", "_a": "A", "_ohm": "Ω", "_bytes": "bytes", "_cycles": "cycles", "_bits": "bits",
}
# Names that are not a physical quantity, each with what it counts or is.
NO_UNIT = {
    "gamma_a": "1 (share)", "gamma_b": "1 (share)", "horizon": "periods", "control_horizon": "periods",
    "solver_max_iter": "iterations", "poles": "1 (z-plane)", "disturbance_matrix": "1",
    "output_disturbance_matrix": "1", "max_clients": "clients", "oversampling": "reads per cycle",
    "baudrate": "bit/s", "retries": "retries", "realtime_priority": "SCHED_FIFO priority",
    "qp_iterations": "iterations", "cycle": "cycles", "skipped_deadlines": "deadlines",
    "step": "steps (from 0)", "split_estimate": "1 (share)", "split_half_width": "1 (share)",
    "model_gamma": "1 (share)", "gamma_a_before": "1 (share)", "gamma_b_before": "1 (share)",
    "gamma_a_half_width": "1 (share)", "gamma_b_half_width": "1 (share)",
}
WORDS = {  # a word, a name, a flag or a number that counts nothing: no unit
    "kind", "linearisation", "target_priority", "design", "disturbance_model", "socket_path", "socket_mode",
    "socket_group", "log_every_cycle", "directory", "fsync", "compact", "oversampling_filter", "device",
    "input_channels", "output_channels", "input_range", "output_range", "library", "heartbeat_do_channel",
    "input_subdevice", "output_subdevice", "analog_reference", "port", "input_address", "output_address",
    "checksum", "sensor_status", "target_clipped", "target_gave_way", "relinearised", "qp_status", "mode",
    "fault", "fallback", "alarms", "trips", "unacknowledged", "controller_reset", "estimator_restarted",
    "overrun", "detail", "data", "name", "steps", "why", "command", "tank", "channel", "pump", "alarm",
    "alarm_state", "late_module", "over_range", "seed", "wall_removed_t1_t2", "wall_removed_t3_t4",
    "adaptation", "adaptation_advice", "adaptation_changed", "adaptation_frozen", "action",
}


class NoUnitRule(ValueError):
    pass


def unit_of(name: str) -> str:
    """The unit of a key or field by its name; NoUnitRule for a name that has none and is not listed."""
    if name in NO_UNIT:
        return NO_UNIT[name]
    if name in WORDS:
        return "—"
    for suffix in sorted(UNIT_SUFFIXES, key=len, reverse=True):
        if name.endswith(suffix):
            return UNIT_SUFFIXES[suffix]
    raise NoUnitRule(f"{name!r} has no unit rule: end its name with its unit (_m, _m3s, _s, ...) or list it "
                     "in docs/hooks/references.py (NO_UNIT or WORDS)")


def toml_value(value) -> str:
    """A default as it is written in the TOML file (none: the key is unset by default)."""
    if value is None:
        return "none"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(toml_value(v) for v in value) + "]"
    return repr(value)


def _num(value) -> str:
    return str(value) if isinstance(value, int) else f"{value:g}"


def _limits(metadata) -> list[str]:
    low = high = None
    lengths: dict[str, int] = {}
    out = []
    for m in metadata:
        if isinstance(m, annotated_types.Ge):
            low = _num(m.ge)
        elif isinstance(m, annotated_types.Gt):
            low = f"above {_num(m.gt)}"
        elif isinstance(m, annotated_types.Le):
            high = _num(m.le)
        elif isinstance(m, annotated_types.Lt):
            high = f"below {_num(m.lt)}"
        elif isinstance(m, annotated_types.MinLen):
            lengths["min"] = m.min_length
        elif isinstance(m, annotated_types.MaxLen):
            lengths["max"] = m.max_length
        elif getattr(m, "pattern", None):
            out.append(f"matches `{m.pattern}`")
    if low is not None or high is not None:
        out.insert(0, f"{low if low is not None else '-inf'} to {high if high is not None else 'inf'}")
    if lengths.get("min") is not None and lengths.get("min") == lengths.get("max"):
        out.insert(0, f"{lengths['min']} values")
    elif lengths:
        out.insert(0, " ".join(f"at {'least' if k == 'min' else 'most'} {v}" for k, v in lengths.items()) + " values")
    return out


def allowed(annotation, metadata=()) -> str:
    """The bounds of a field's type, outermost first: lengths of a list, then the bounds of its items."""
    parts = _limits(metadata)
    origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    if origin is typing.Annotated:
        return allowed(args[0], tuple(metadata) + tuple(a for a in args[1:]))
    if origin in (typing.Union, types.UnionType):
        inner = [allowed(a) for a in args if a is not type(None)]
        return "; ".join(p for p in parts + inner if p) + ("; or unset" if type(None) in args else "")
    if origin is typing.Literal:
        return " or ".join(toml_value(a) for a in args)
    if origin is list:
        item = allowed(args[0])
        return ", ".join(p for p in parts + ([f"each {item}"] if item else []) if p)
    flat = []
    for m in metadata:  # pydantic keeps a FieldInfo's own constraints in its metadata
        flat.extend(getattr(m, "metadata", [m]))
    text = "; ".join(_limits(flat) or parts)
    return text.replace(" values", " characters") if annotation is str else text


def _describe(table: str, key: str) -> str:
    text = DESCRIPTIONS.get(table, {}).get(key)
    if not text:
        log.warning("docs/hooks/descriptions.toml: [%s] has no description of %r", table, key)
        return ""
    return " ".join(text.split())


def config_rows() -> list[dict]:
    """One row per configuration key: key, unit, default, allowed, description (drivers: one set per kind)."""
    from drivers import driver_kinds, driver_section
    from qtsd.config import Config

    sections: list[tuple[str, str, type[BaseModel]]] = [
        (name, name, field.annotation) for name, field in Config.model_fields.items() if name != "driver"]
    sections += [(f"driver.{kind}", "driver", driver_section(kind)) for kind in driver_kinds()]
    rows = []
    for table, prefix, model in sections:
        for name, field in model.model_fields.items():
            key = f"{prefix}.{name}"
            default = "required" if field.is_required() else toml_value(field.get_default(call_default_factory=True))
            try:
                unit = unit_of(name)
            except NoUnitRule as e:
                log.warning("config key %s: %s", key, e)
                unit = "?"
            rows.append({"table": table, "key": key, "unit": unit, "default": default,
                         "allowed": allowed(field.annotation, field.metadata),
                         "description": _describe(table if prefix == "driver" else "config", key)})
    return rows


def scenario_rows() -> list[dict]:
    """One row per scenario key: the top level, [plant], [[setpoint]] and each [[event]] kind's fields."""
    import typing as t

    from qtsd.scenario import PlantTruth, Scenario, Setpoint

    event_union = t.get_args(t.get_args(Scenario.model_fields["event"].annotation)[0])[0]
    sections = [("top level", "", Scenario, ("plant", "setpoint", "event")), ("[plant]", "plant.", PlantTruth, ()),
                ("[[setpoint]]", "setpoint.", Setpoint, ())]
    for model in t.get_args(event_union):
        kind = t.get_args(model.model_fields["kind"].annotation)[0]
        sections.append((f'[[event]] with kind = "{kind}"', "event.", model, ("kind",)))
    rows = []
    for table, prefix, model, skip in sections:
        for name, field in model.model_fields.items():
            if name in skip:
                continue
            key = f"{prefix}{name}"
            try:
                unit = unit_of(name)
            except NoUnitRule as e:
                log.warning("scenario key %s: %s", key, e)
                unit = "?"
            default = "required" if field.is_required() else toml_value(field.get_default(call_default_factory=True))
            rows.append({"table": table, "key": key, "unit": unit, "default": default,
                         "allowed": allowed(field.annotation, field.metadata),
                         "description": _describe("scenario", key)})
    return rows


def scenario_reference() -> str:
    out, table = [], None
    rows = scenario_rows()
    _stale("scenario", {r["key"] for r in rows})
    for row in rows:
        if row["table"] != table:
            table = row["table"]
            out += ["", f"### `{table}`", "", "| key | unit | default | allowed | meaning |", "|---|---|---|---|---|"]
        out.append(f"| `{row['key']}` | {row['unit']} | `{_cell(row['default'])}` | {_cell(row['allowed'])} | "
                   f"{_cell(row['description'])} |")
    return "\n".join(out) + "\n"


def _cell(text: str) -> str:
    return text.replace("|", "\\|").replace("\n", " ")


def _stale(table: str, described: set[str]) -> None:
    for key in sorted(set(DESCRIPTIONS.get(table, {})) - described):
        log.warning("docs/hooks/descriptions.toml: [%s] describes %r, which the code does not have", table, key)


def config_reference() -> str:
    out, table = [], None
    rows = config_rows()
    for name in {r["table"] if r["table"].startswith("driver.") else "config" for r in rows}:
        _stale(name, {r["key"] for r in rows if (r["table"] if r["table"].startswith("driver.") else "config") == name})
    for row in rows:
        if row["table"] != table:
            table = row["table"]
            title = (f"`[driver]` with `kind = \"{table.split('.', 1)[1]}\"`" if table.startswith("driver.")
                     else f"`[{table}]`")
            out += ["", f"### {title}", "", "| key | unit | default | allowed | meaning |", "|---|---|---|---|---|"]
        out.append(f"| `{row['key']}` | {row['unit']} | `{_cell(row['default'])}` | {_cell(row['allowed'])} | "
                   f"{_cell(row['description'])} |")
    return "\n".join(out) + "\n"


def log_rows() -> list[dict]:
    """One row per field of each channel: topic, field, unit, required, type, description."""
    from qtsd.recording.writer import TOPICS
    from qtsd.runtime.events import DATA_SCHEMA

    rows = []
    channels = list(TOPICS.items()) + [("/qtsd/event data", DATA_SCHEMA)]
    for topic, schema in channels:
        required = set(schema.get("required", ()))
        for name, prop in schema["properties"].items():
            try:
                unit = unit_of(name)
            except NoUnitRule as e:
                log.warning("log field %s %s: %s", topic, name, e)
                unit = "?"
            keys = list(prop.get("properties", ())) or list(prop.get("items", {}).get("properties", ()))
            kind = prop.get("type", "object")
            if kind == "object" and keys:
                kind = "object of " + ", ".join(keys)
            elif kind == "array" and keys:
                kind = "array of objects of " + ", ".join(keys)
            elif "enum" in prop:
                kind = " or ".join(f"`{v}`" for v in prop["enum"])
            text = DESCRIPTIONS.get("log", {}).get(f"{topic} {name}") or prop.get("description", "")
            if not text:
                log.warning("docs/hooks/descriptions.toml: [log] has no description of %r", f"{topic} {name}")
            rows.append({"topic": topic, "field": name, "unit": unit,
                         "default": "always" if name in required else "optional",
                         "type": kind, "description": " ".join(text.split())})
    return rows


def log_fields() -> str:
    out, topic = [], None
    rows = log_rows()
    _stale("log", {f"{r['topic']} {r['field']}" for r in rows})
    for row in rows:
        if row["topic"] != topic:
            topic = row["topic"]
            out += ["", f"### `{topic}`", "", "| field | unit | when | type | meaning |", "|---|---|---|---|---|"]
        out.append(f"| `{row['field']}` | {row['unit']} | {row['default']} | {_cell(row['type'])} | "
                   f"{_cell(row['description'])} |")
    return "\n".join(out) + "\n"


MARKERS = {"<!-- qtsd:config-reference -->": config_reference, "<!-- qtsd:log-fields -->": log_fields,
           "<!-- qtsd:scenario-reference -->": scenario_reference}


def on_page_markdown(markdown: str, page, config, files) -> str:
    for marker, make in MARKERS.items():
        if marker in markdown:
            markdown = markdown.replace(marker, make())
    return markdown
