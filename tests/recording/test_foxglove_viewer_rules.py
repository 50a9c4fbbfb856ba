"""Every channel of a qtsd log is one that Foxglove and Lichtblick can show, and the layout plots it.

The viewers turn a channel's JSON Schema into datatypes with parseJsonSchema; where it throws, the
player reports "Error in topic" and drops the channel (no plot, an empty Raw Messages panel). The
rules below are written out here from the viewers' source, not from qtsd's schemas:

- Lichtblick: github.com/lichtblick-suite/lichtblick at 66adecb99ca4363b1028c750919c9046609f5c85 (2026-08-07),
  packages/mcap-support/src/parseJsonSchema.ts and packages/mcap-support/src/parseChannel.ts.
- Foxglove Studio, its origin: github.com/foxglove/studio at 9abf66535509a1bc62df53a3508e627415a620e3,
  the same two files.
  The two differ twice and both are followed: Foxglove reads ``schema.properties`` with no default
  (an object without ``properties`` throws), and types every integer uint32, where Lichtblick gives
  int32 unless ``minimum`` or ``exclusiveMinimum`` is a number >= 0.
- Message paths of the layout: packages/message-path/src/grammar.ne (Lichtblick).
- Plots: packages/suite-base/src/panels/Plot/builders/TimestampDatasetsBuilder.ts,
  readMessagePathItems, skips an item that is not a chart value (utils/datum.ts, isChartValue:
  undefined and null are not), so a value left out of a message is no point; the series then
  joins its neighbours with a line unless its ``showLine`` is false (PlotCoordinator.ts, showLine
  defaults to true). A number given as a series path is a reference line (utils/config.ts,
  isReferenceLinePlotPathType: ``!isNaN(Number.parseFloat(value))``).
"""

from __future__ import annotations

import json
import math
import re
import sys
from pathlib import Path

import jsonschema
import pytest
from mcap.reader import make_reader

from qtsd.runtime.events import payloads
from qtsd.recording.reader import log_files
from qtsd.recording.writer import EVENT_SCHEMA
from helpers import warm
from helpers.service_harness import DaemonProcess

ROOT = Path(__file__).resolve().parents[2]
LAYOUT = ROOT / "config" / "foxglove" / "qtsd-layout.json"
OLD_LOG = ROOT / "tests" / "data" / "qtsd-0.1.0-drill.mcap"
DRILL = ROOT / "config" / "scenarios" / "fault-drill.toml"
VIEWERS = ("lichtblick", "foxglove")
NUMERIC = {"float32", "float64", "int8", "int16", "int32", "int64", "uint8", "uint16", "uint32", "uint64"}


class ViewerError(Exception):
    """Where the viewer throws: the channel is dropped."""


def _is_js_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)  # typeof x === "number"


def _integer_type(schema: dict, viewer: str) -> str:
    if viewer == "foxglove":
        return "uint32"  # foxglove/studio parseJsonSchema.ts: case "integer" -> "uint32"
    # lichtblick parseJsonSchema.ts lines 103-113 (fields) and 151-161 (array items)
    for bound in ("minimum", "exclusiveMinimum"):
        if _is_js_number(schema.get(bound)) and schema[bound] >= 0:
            return "uint32"
    return "int32"


def parse_json_schema(root: dict, root_type_name: str, viewer: str) -> dict[str, list[dict]]:
    """The datatypes parseJsonSchema makes of a schema: {type name: [field, ...]}; ViewerError where it throws."""
    datatypes: dict[str, list[dict]] = {}

    def add_fields(schema, type_name: str, key_path: list[str]) -> None:
        # lines 38-42: every schema it recurses into must say "type": "object"
        if not isinstance(schema, dict) or schema.get("type") != "object":
            got = schema.get("type") if isinstance(schema, dict) else schema
            raise ViewerError(f'Expected "type": "object" for schema {type_name}, got {json.dumps(got)}')
        properties = schema.get("properties")
        if properties is None:
            if viewer == "foxglove":  # Object.entries(undefined) throws
                raise ViewerError(f"{type_name}: Cannot convert undefined or null to object")
            properties = {}  # lichtblick line 43: `schema.properties ?? {}`
        fields: list[dict] = []
        for name, field in properties.items():
            where = ".".join(key_path + [name])
            one_of = field.get("oneOf")
            if isinstance(one_of, list):  # lines 45-64: only an enum of numbers
                if all(isinstance(a, dict) and _is_js_number(a.get("const")) for a in one_of):
                    fields += [{"name": a.get("title"), "type": "uint32", "isConstant": True, "value": a["const"]}
                               for a in one_of]
                    fields.append({"name": name, "type": "uint32"})
                    continue
                raise ViewerError(f"Unsupported type for {where}: oneOf alternatives must have number values")
            kind = field.get("type")  # line 65: `switch (fieldSchema.type)`, so a list of types matches no case
            if kind == "boolean":
                fields.append({"name": name, "type": "bool"})
            elif kind == "string":  # lines 69-98
                encoding = field.get("contentEncoding")
                if encoding is None:
                    fields.append({"name": name, "type": "string"})
                elif encoding == "base64":
                    fields.append({"name": name, "type": "uint8", "isArray": True})
                else:
                    raise ViewerError(f"Unsupported contentEncoding {json.dumps(encoding)} in {where}")
            elif kind == "number":
                fields.append({"name": name, "type": "float64"})
            elif kind == "integer":
                fields.append({"name": name, "type": _integer_type(field, viewer)})
            elif kind == "object":  # lines 114-131: a nested type named <parent>.<field>
                nested = f"{type_name}.{name}"
                add_fields(field, nested, key_path + [name])
                fields.append({"name": name, "type": nested, "isComplex": True})
            elif kind == "array":  # lines 132-194
                items = field.get("items")
                if not isinstance(items, dict):  # `itemSchema.type` of undefined (or of a tuple list)
                    raise ViewerError(f"Unsupported type undefined for array item {where}")
                item_kind = items.get("type")
                if item_kind == "boolean":
                    fields.append({"name": name, "type": "bool", "isArray": True})
                elif item_kind == "string":
                    if items.get("contentEncoding") is not None:
                        raise ViewerError(f"Unsupported contentEncoding for array item {where}")
                    fields.append({"name": name, "type": "string", "isArray": True})
                elif item_kind == "number":
                    fields.append({"name": name, "type": "float64", "isArray": True})
                elif item_kind == "integer":
                    fields.append({"name": name, "type": _integer_type(items, viewer), "isArray": True})
                elif item_kind == "object":
                    nested = f"{type_name}.{name}"
                    add_fields(items, nested, key_path + [name])
                    fields.append({"name": name, "type": nested, "isComplex": True, "isArray": True})
                else:  # an array of arrays, a list of types, null: lines 186-191
                    raise ViewerError(f"Unsupported type {json.dumps(item_kind)} for array item {where}")
            else:  # "null", a list of types, no type at all: lines 195-201
                raise ViewerError(f"Unsupported type {json.dumps(kind)} for {where}")
        datatypes[type_name] = fields

    add_fields(root, root_type_name, [])
    return datatypes


def parse_channel(message_encoding: str, schema_name: str, schema_encoding: str, schema_data: bytes,
                  viewer: str) -> dict[str, list[dict]]:
    """parseChannel.ts lines 102-130, the JSON branch: the datatypes of a channel, ViewerError where it throws."""
    assert message_encoding == "json", "qtsd writes JSON messages only; the other branches are not written out"
    if schema_encoding != "jsonschema":
        raise ViewerError(f"Message encoding json with schema encoding '{schema_encoding}' is not supported")
    if len(schema_data) == 0:
        return {}  # no schema: plain JSON.parse, no datatypes
    schema = json.loads(schema_data)
    if not isinstance(schema, dict):
        raise ViewerError(f"Invalid schema, expected JSON object, got {type(schema).__name__}")
    return parse_json_schema(schema, schema_name, viewer)  # the root type is named after the schema


# grammar.ne: main -> topicName messagePath; topicName -> slashID:+ with slashID -> "/" id:?;
# id -> [a-zA-Z0-9_-]:+; messagePathElement -> "." name slice:? ; slice -> "[" integer "]".
# (Filters, quoted names, slices with ":" and modifiers exist too: the layout uses none, and a path
# that uses one fails here rather than being half-checked.)
TOPIC = r"(?:/[A-Za-z0-9_-]*)+"
ELEMENT = re.compile(r"\.([A-Za-z0-9_-]+)(?:\[(-?[0-9]+)\])?")
MESSAGE_PATH = re.compile(rf"^(?P<topic>{TOPIC})(?P<rest>(?:{ELEMENT.pattern})*)$")


def split_path(path: str) -> tuple[str, list[tuple[str, int | None]]]:
    m = MESSAGE_PATH.match(path)
    assert m, f"{path}: not a message path of the form the layout is checked for"
    return m["topic"], [(name, int(index) if index else None) for name, index in ELEMENT.findall(m["rest"])]


def resolve_type(datatypes: dict, root: str, elements) -> str:
    """The datatype a path ends on, walking the viewer's datatypes; AssertionError where it leads nowhere."""
    type_name, last = root, None
    for i, (name, index) in enumerate(elements):
        assert type_name is not None, f"{elements[i - 1][0]} is a {last}, it has no field {name}"
        fields = {f["name"]: f for f in datatypes[type_name] if not f.get("isConstant")}
        assert name in fields, f"{type_name} has no field {name} (it has {sorted(fields)})"
        field = fields[name]
        assert field.get("isArray", False) == (index is not None), f"{name}: an array needs an index, a value none"
        type_name, last = (field["type"], None) if field.get("isComplex") else (None, field["type"])
    assert last is not None, f"the path ends on the object {type_name}, not on a value"
    return last


MISSING = object()


def value_at(message: dict, elements):
    """What the path gives in one message (MISSING where a key is left out: no point in the plot)."""
    value = message
    for name, index in elements:
        if not isinstance(value, dict) or name not in value:
            return MISSING
        value = value[name]
        if index is not None:
            if not isinstance(value, list) or not -len(value) <= index < len(value):
                return MISSING
            value = value[index]
    return value


def read_log(path: Path, viewer: str) -> dict:
    """Per topic, every file's parsed datatypes and root type name, and the messages; the schemas as text."""
    topics: dict[str, dict] = {}
    for f in log_files(path):
        with open(f, "rb") as stream:
            reader = make_reader(stream)
            summary = reader.get_summary()
            assert summary is not None, f"{f}: closed files have a summary"
            for channel in summary.channels.values():  # every channel, also one without messages
                schema = summary.schemas[channel.schema_id]
                entry = topics.setdefault(channel.topic, {"messages": [], "schemas": set()})
                entry["datatypes"] = parse_channel(channel.message_encoding, schema.name, schema.encoding,
                                                   schema.data, viewer)
                entry["root"] = schema.name
                entry["schemas"].add(schema.data)
            for _, channel, message in reader.iter_messages(log_time_order=False):
                topics[channel.topic]["messages"].append(json.loads(message.data))
    return topics


def _qtsd(*args, cwd=None) -> None:
    env = {"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"}
    done = warm.run([sys.executable, "-m", "qtsd.cli", *args], env=env, cwd=cwd, capture_output=True,
                          text=True, timeout=300)
    assert done.returncode == 0, done.stderr


@pytest.fixture(scope="module")
def logs(tmp_path_factory) -> dict[str, Path]:
    """A dry run, a fault drill, and the daemon's rotated directory (on the simulated plant, faults included)."""
    tmp = tmp_path_factory.mktemp("viewer")
    _qtsd("sim", "--log", str(tmp / "sim.mcap"))
    _qtsd("sim", str(DRILL), "--log", str(tmp / "drill.mcap"))
    # 80 cycles of 4 s, a file every 100 s: the drill's open h2 sensor (200-240 s) falls inside; with the
    # cycle's details (recorder.detail, off in the dry runs above), so that their channel meets the rules too
    config = tmp / "qtsd.toml"
    config.write_text("[recorder]\nrotate_interval_s = 100.0\ndetail = true\n")
    _qtsd("run", str(config), "--speed", "100", "--socket", str(tmp / "ctl.sock"), "--log-dir", str(tmp / "daemon"),
          "--scenario", str(DRILL), "--cycles", "80", cwd=tmp)
    assert len(log_files(tmp / "daemon")) >= 3  # rotated: every file is checked
    return {"sim": tmp / "sim.mcap", "drill": tmp / "drill.mcap", "daemon": tmp / "daemon"}


@pytest.fixture(scope="module")
def experiment_logs(tmp_path_factory) -> dict[str, Path]:
    """Logs with experiment events: `qtsd rehearse`, and a daemon driven by `qtsd ctl experiment`."""
    tmp = tmp_path_factory.mktemp("experiments")
    _qtsd("rehearse", "drain-a2", "--log", str(tmp / "rehearse.mcap"))
    d = DaemonProcess(tmp, speed=100)
    try:
        d.wait_ready()
        started = d.ctl({"cmd": "status"})["t_s"]
        _qtsd("ctl", "--socket", str(d.socket), "experiment", "gamma-steps", "--step", "6e-6", "5e-6", "8",
              "--step", "0", "8e-6", "8")
        d.wait_plant_time(started + 40)  # both steps held, and the end
        for command in (("setpoint", "0.1", "0.075"), ("mode", "manual", "--flows", "6e-6", "0")):
            _qtsd("ctl", "--socket", str(d.socket), *command)
        d.stop()
    finally:
        d.kill()
    assert d.proc.returncode == 0, d.stderr()
    return {"rehearse": tmp / "rehearse.mcap", "experiment": d.log}


@pytest.fixture(scope="module")
def layout() -> dict:
    return json.loads(LAYOUT.read_text())


def _series(layout: dict) -> list[dict]:
    return [p for pid, cfg in layout["configById"].items() if pid.startswith("Plot!") for p in cfg["paths"]]


def _is_reference_line(value: str) -> bool:
    return re.match(r"^\s*[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?", value) is not None  # parseFloat gives a number


@pytest.mark.parametrize("viewer", VIEWERS)
def test_the_rules_drop_what_the_viewer_drops(viewer):
    obj = {"type": "object"}
    for bad, words in [
        ({"properties": {"v": {"type": ["number", "null"]}}}, 'Unsupported type \\["number", "null"\\] for v'),
        ({"properties": {"v": {"type": "array", "items": {"type": ["number", "null"]}}}}, "for array item v"),
        ({"properties": {"v": {"type": "array", "items": {"type": "array", "items": {"type": "number"}}}}},
         'Unsupported type "array" for array item v'),
        ({"properties": {"v": {"oneOf": [{"type": "null"}, {"type": "number"}]}}}, "oneOf alternatives"),
        ({"properties": {"v": {"type": "null"}}}, 'Unsupported type "null"'),
    ]:
        with pytest.raises(ViewerError, match=words):
            parse_json_schema({**obj, **bad}, "T", viewer)
    enum = {"oneOf": [{"title": "OFF", "const": 0}, {"title": "ON", "const": 1}]}
    types = parse_json_schema({**obj, "properties": {"s": enum, "p": {"type": "object", "properties": {
        "x": {"type": "number"}}}}}, "T", viewer)
    assert types == {"T.p": [{"name": "x", "type": "float64"}],
                     "T": [{"name": "OFF", "type": "uint32", "isConstant": True, "value": 0},
                           {"name": "ON", "type": "uint32", "isConstant": True, "value": 1},
                           {"name": "s", "type": "uint32"}, {"name": "p", "type": "T.p", "isComplex": True}]}
    # what qtsd 0.1.0 wrote: its cycle channel is dropped by both viewers
    with open(OLD_LOG, "rb") as f:
        summary = make_reader(f).get_summary()
    cycle = next(summary.schemas[c.schema_id] for c in summary.channels.values() if c.topic == "/qtsd/cycle")
    with pytest.raises(ViewerError, match="raw_v"):
        parse_channel("json", cycle.name, cycle.encoding, cycle.data, viewer)


@pytest.mark.slow
@pytest.mark.parametrize("viewer", VIEWERS)
@pytest.mark.parametrize("which", ["sim", "drill", "daemon", "rehearse", "experiment"])
def test_every_channel_parses_and_every_message_fits_its_schema(logs, experiment_logs, which, viewer):
    topics = read_log({**logs, **experiment_logs}[which], viewer)
    assert {"/qtsd/cycle", "/qtsd/event", "/qtsd/sim/plant"} <= set(topics)
    assert ("/qtsd/cycle/detail" in topics) == (which == "daemon")  # off unless recorder.detail
    for topic, entry in topics.items():
        assert entry["datatypes"], f"{topic}: no datatypes"
        (schema,) = entry["schemas"]  # the same schema in every file of a run
        validator = jsonschema.Draft202012Validator(json.loads(schema))
        for message in entry["messages"]:
            validator.validate(message)
        assert entry["messages"] or topic == "/qtsd/sim/plant", f"{topic}: no messages in the {which} log"


@pytest.mark.slow
@pytest.mark.parametrize("viewer", VIEWERS)
def test_every_layout_series_resolves_to_a_number_in_every_log(logs, layout, viewer):
    series = _series(layout)
    paths = [s["value"] for s in series if not _is_reference_line(s["value"])]
    assert len(paths) == 20 and len(series) - len(paths) == 4  # and four limits drawn as reference lines
    for which, path in logs.items():
        topics = read_log(path, viewer)
        for value in paths:
            topic, elements = split_path(value)
            entry = topics[topic]
            assert resolve_type(entry["datatypes"], entry["root"], elements) in NUMERIC, (which, value)
            got = [value_at(m, elements) for m in entry["messages"]]
            # every message gives a finite number or nothing at all: never null, never a string
            assert all(v is MISSING or (_is_js_number(v) and math.isfinite(v)) for v in got), (which, value)
            assert any(v is not MISSING for v in got), (which, value)
    for pid, cfg in layout["configById"].items():  # the Raw Messages panels show a channel that parses
        if pid.startswith("RawMessages!"):
            for which, path in logs.items():
                assert read_log(path, viewer)[cfg["topicPath"]]["datatypes"], (which, pid)


@pytest.mark.slow
@pytest.mark.parametrize("which", ["drill", "daemon"])
def test_a_failed_sensors_level_is_a_gap_not_a_zero(logs, layout, which):
    cycles = read_log(logs[which], "lichtblick")["/qtsd/cycle"]["messages"]
    failed = [(c, i) for c in cycles for i, status in enumerate(c["sensor_status"]) if status == "failed"]
    # the drill opens the h2 loop for 20 s (5 cycles of 4 s at 200 s); the dry run sees the DAQ fail too.
    # The daemon at --speed 100 on a loaded machine may skip a deadline in that window (skipped_deadlines).
    opened = [c for c, i in failed if i == 1 and 200.0 <= c["t_s"] < 220.0]
    skipped = sum(c.get("skipped_deadlines", 0) for c in cycles if 200.0 <= c["t_s"] < 224.0)
    assert opened and len(opened) + skipped >= 5
    for c, i in failed:
        assert f"h{i + 1}" not in c["levels_m"], c["levels_m"]  # left out: not 0, not null
        assert f"h{i + 1}" not in c["estimator_levels_m"]
    # and the plot of that level has no point there, and draws points so that the gap shows
    h2 = next(s for s in _series(layout) if s["value"] == "/qtsd/cycle.levels_m.h2")
    _, elements = split_path(h2["value"])
    assert all(value_at(c, elements) is MISSING for c, i in failed if i == 1)
    assert h2["showLine"] is False
    ok = [c for c in cycles if c["sensor_status"][1] == "ok"]
    assert all(_is_js_number(value_at(c, elements)) for c in ok)


@pytest.mark.slow
def test_every_series_that_has_gaps_in_the_fault_drill_is_drawn_as_points(logs, layout):
    topics = read_log(logs["drill"], "lichtblick")
    gaps = 0
    for s in _series(layout):
        if _is_reference_line(s["value"]):
            continue
        topic, elements = split_path(s["value"])
        if any(value_at(m, elements) is MISSING for m in topics[topic]["messages"]):
            gaps += 1
            assert s.get("showLine", True) is False, f"{s['value']}: a line would join the values around its gap"
    assert gaps >= 10  # the levels during the open loop and the DAQ error, the estimates while it is down


@pytest.mark.parametrize("viewer", VIEWERS)
def test_every_field_of_every_event_payload_is_a_declared_viewer_type(viewer):
    # Foxglove throws on an object without properties, and neither viewer has a type for a field it
    # was not told of: every payload field of every kind is declared, objects down to their numbers
    types = parse_json_schema(EVENT_SCHEMA, "qtsd.Event", viewer)
    fields = {name: {f["name"]: f for f in flist} for name, flist in types.items()}
    assert {"t_s", "kind", "detail", "data"} <= set(fields["qtsd.Event"])
    data = fields["qtsd.Event.data"]
    for kind, names in payloads().items():
        assert set(names) <= set(data), kind
    for path in ("data.flows_m3s.pump_a", "data.flows_m3s.pump_b", "data.hold_s", "data.step", "data.duration_s",
                 "data.area_m2", "data.bias_m", "data.channel", "data.tank", "data.pump", "data.steps[0].hold_s",
                 "data.steps[0].flows_m3s.pump_b"):
        _, elements = split_path(f"/qtsd/event.{path}")
        assert resolve_type(types, "qtsd.Event", elements) in NUMERIC, path
    assert data["name"]["type"] == data["why"]["type"] == "string"


@pytest.mark.slow
@pytest.mark.parametrize("viewer", VIEWERS)
@pytest.mark.parametrize("which", ["rehearse", "experiment"])
def test_an_experiments_flows_plot_from_its_events(experiment_logs, which, viewer):
    topics = read_log(experiment_logs[which], viewer)
    entry = topics["/qtsd/event"]
    by_kind = {}
    for m in entry["messages"]:
        by_kind.setdefault(m["kind"], []).append(m)
    assert {"experiment_start", "experiment_step", "experiment_end"} <= set(by_kind), sorted(by_kind)
    _, elements = split_path("/qtsd/event.data.flows_m3s.pump_b")
    assert resolve_type(entry["datatypes"], entry["root"], elements) in NUMERIC
    flows = [value_at(m, elements) for m in by_kind["experiment_step"]]
    assert all(_is_js_number(q) for q in flows) and len(flows) >= (1 if which == "rehearse" else 2)
    if which == "experiment":  # the operator's steps, in m^3/s, one per step event
        assert flows == [5e-6, 8e-6]
        (start,) = by_kind["experiment_start"]
        assert start["data"]["steps"] == [{"flows_m3s": {"pump_a": 6e-6, "pump_b": 5e-6}, "hold_s": 8.0},
                                          {"flows_m3s": {"pump_a": 0.0, "pump_b": 8e-6}, "hold_s": 8.0}]
        assert by_kind["experiment_end"][0]["data"] == {"name": "gamma-steps", "why": "complete"}
        assert [c["data"] for c in by_kind["command"]] == [
            {"command": "setpoint", "setpoint_m": {"h2": 0.1, "h4": 0.075}},
            {"command": "mode", "mode": "manual", "flows_m3s": {"pump_a": 6e-6, "pump_b": 0.0}}]
        assert [c["detail"] for c in by_kind["command"]] == [
            "setpoint h2 100 mm, h4 75 mm", "mode manual, pumps 6 and 0 ml/s"]


@pytest.mark.slow
@pytest.mark.parametrize("which", ["sim", "drill", "daemon", "rehearse", "experiment"])
def test_no_event_detail_is_json(logs, experiment_logs, which):
    # a detail is a sentence for a person; what a tool reads is in data (a string field holding JSON
    # is one a viewer can neither plot nor filter on)
    events = read_log({**logs, **experiment_logs}[which], "lichtblick")["/qtsd/event"]["messages"]
    assert events
    for e in events:
        assert e["detail"], e
        try:
            parsed = json.loads(e["detail"])
        except ValueError:
            continue
        assert not isinstance(parsed, (dict, list)), e
    with_data = {e["kind"] for e in events if "data" in e}
    expected = {"sim": set(), "drill": {"sensor_open", "sensor_stuck", "pump_fail", "daq_error", "leak", "sensor_bias"},
                "daemon": set(), "rehearse": {"experiment_start", "experiment_step", "experiment_end"},
                "experiment": {"experiment_start", "experiment_step", "experiment_end", "command"}}[which]
    assert expected <= with_data, (which, with_data)
