"""Event payloads (qtsd.runtime.events): structured in the log, read back by the tools, refused by name when malformed.

The viewers' side (every payload field a declared type in Foxglove and Lichtblick, no detail that is
JSON in the logs of a dry run, a rehearsal and the daemon) is in test_foxglove_viewer_rules.py.
"""

from __future__ import annotations

import csv
import json
import sys
from pathlib import Path
from typing import get_args

import orjson
import pytest

from helpers import warm
from helpers.fuzz_toml import run_cli
from qtsd.config import Config
from qtsd.errors import QtsdError
from qtsd.runtime.events import command, experiment_end, experiment_start, experiment_step, payload, payloads, scenario_event
from qtsd.recording.reader import read_run
from qtsd.recording.writer import Recorder
from qtsd.scenario import Event

ROOT = Path(__file__).resolve().parents[2]
META = {"config": Config().model_dump_json()}
# one of each scenario event kind, with values no default has
SCENARIO_EVENTS = [
    {"kind": "outlet_area", "at_s": 10.0, "tank": 2, "area_m2": 3.25e-6},
    {"kind": "leak", "at_s": 20.0, "tank": 3, "area_m2": 1.5e-6},
    {"kind": "sensor_open", "at_s": 30.0, "channel": 2, "duration_s": 20.0},
    {"kind": "sensor_stuck", "at_s": 40.0, "channel": 4, "duration_s": 30.0},
    {"kind": "sensor_bias", "at_s": 50.0, "channel": 1, "bias_m": -0.0125},
    {"kind": "pump_fail", "at_s": 60.0, "pump": 2, "duration_s": 12.0},
    {"kind": "daq_error", "at_s": 70.0, "duration_s": 10.0},
]


def _cli(*args):
    done = warm.run([sys.executable, "-m", "qtsd.cli", *map(str, args)], capture_output=True, text=True,
                          env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"}, timeout=120)
    return done.returncode, done.stdout, done.stderr


def _scenario_events():
    from pydantic import TypeAdapter

    adapter = TypeAdapter(Event)
    return [adapter.validate_python(e) for e in SCENARIO_EVENTS]


def test_every_scenario_event_kind_is_covered():
    # every kind qtsd.scenario knows has a payload declared and a sample here
    kinds = {get_args(m.model_fields["kind"].annotation)[0] for m in get_args(get_args(Event)[0])}
    assert kinds == {e["kind"] for e in SCENARIO_EVENTS} and kinds <= set(payloads())


def test_every_payload_reads_back_as_it_was_given(tmp_path):
    log = tmp_path / "events.mcap"
    given = []
    with Recorder(log, 0, META) as rec:
        for kind, (detail, data) in [
            ("experiment_start", experiment_start("gamma-steps", [((6e-6, 5e-6), 300.0), ((0.0, 8e-6), 450.5)])),
            ("experiment_step", experiment_step("gamma-steps", 1, (0.0, 8e-6), 450.5)),
            ("experiment_end", experiment_end("gamma-steps", "cancelled by a mode command")),
        ]:
            rec.event(1.0, kind, detail, data)
            given.append((kind, detail, data))
        for e in _scenario_events():
            detail, data = scenario_event(e)
            rec.event(e.at_s, e.kind, detail, data)
            given.append((e.kind, detail, data))
        rec.event(99.0, "stop", "end of scenario")
    run = read_run(log)
    assert [(e["kind"], e["detail"], e.get("data")) for e in run.events] == given + [("stop", "end of scenario", None)]
    start = run.events[0]["data"]
    assert start == {"name": "gamma-steps", "steps": [{"flows_m3s": [6e-6, 5e-6], "hold_s": 300.0},
                                                      {"flows_m3s": [0.0, 8e-6], "hold_s": 450.5}]}
    # the scenario's fields, exactly as the scenario gave them (kind and at_s are the event's own)
    assert [e["data"] for e in run.events[3:10]] == [{k: v for k, v in s.items() if k not in ("kind", "at_s")}
                                                      for s in SCENARIO_EVENTS]


def test_an_operators_command_is_a_sentence_and_its_fields(tmp_path):
    from qtsd.runtime.commands import ResetTrip, SetMode, SetSetpoint

    given = [command(c) for c in (SetSetpoint((0.0935, 0.0675)), SetMode("manual", (6e-6, 0.0)),
                                  SetMode("manual", None), SetMode("auto", None), ResetTrip("T2"), ResetTrip(None))]
    assert [d for d, _ in given] == ["setpoint h2 93.5 mm, h4 67.5 mm", "mode manual, pumps 6 and 0 ml/s",
                                     "mode manual, holding the present flows", "mode auto", "reset T2",
                                     "reset every latched trip"]
    log = tmp_path / "commands.mcap"
    with Recorder(log, 0, META) as rec:
        for detail, data in given:
            rec.event(0.0, "command", detail, data)
    assert [e["data"] for e in read_run(log).events] == [
        {"command": "setpoint", "setpoint_m": [0.0935, 0.0675]},
        {"command": "mode", "mode": "manual", "flows_m3s": [6e-6, 0.0]},
        {"command": "mode", "mode": "manual"}, {"command": "mode", "mode": "auto"},
        {"command": "reset", "tank": 2}, {"command": "reset"}]


def test_a_detail_is_a_sentence_that_names_the_numbers():
    detail, _ = experiment_step("drain-a2", 2, (6e-6, 0.0), 300.0)
    assert detail == "experiment drain-a2, step 2: pumps 6 and 0 ml/s for 300 s"
    assert experiment_start("drain-a2", [((0.0, 0.0), 300.0)])[0] == "experiment drain-a2: 1 step, 300 s"
    sentences = {e.kind: scenario_event(e)[0] for e in _scenario_events()}
    assert sentences["sensor_open"] == "the transmitter of channel 2 is open (0 mA) for 20 s"
    assert sentences["pump_fail"] == "pump 2 delivers no flow for 12 s"
    assert sentences["outlet_area"] == "the outlet of T2 now has 3.25e-06 m2"


def test_the_payload_of_an_older_log_is_its_json_detail():
    # qtsd 0.1.0 and the form-2 logs before data: the fields were JSON in the detail
    assert payload({"kind": "experiment_end", "detail": '{"name": "drain-a2", "why": "complete"}'}) == \
        {"name": "drain-a2", "why": "complete"}
    assert payload({"kind": "experiment_end", "detail": "experiment drain-a2 ended: complete",
                    "data": {"name": "drain-a2", "why": "complete"}})["name"] == "drain-a2"
    for detail in ("dry run, controller mpc", "[1, 2]", "{not json", ""):
        assert payload({"kind": "start", "detail": detail}) is None


def _raw_event_log(path: Path, message: dict) -> None:
    """A log whose one event is ``message`` as given: the Recorder would not write a wrong payload."""
    with Recorder(path, 0, META) as rec:
        rec._writer.add_message(rec._channels["/qtsd/event"], log_time=0, publish_time=0, sequence=1,
                                data=orjson.dumps(message))


@pytest.mark.parametrize("data, words", [
    ("drain-a2", "is not an object"),
    ({"name": 3}, "name is not a string"),
    ({"flows_m3s": [6e-6, 0.0]}, "flows_m3s is not an object of pump_a and pump_b values"),
    ({"flows_m3s": {"pump_a": 6e-6}}, "flows_m3s is not an object of pump_a and pump_b values"),
    ({"flows_m3s": {"pump_a": 6e-6, "pump_b": "x"}}, "flows_m3s is not an object"),
    ({"step": -1}, "step is not a whole number from 0"),
    ({"step": True}, "step is not a whole number"),
    ({"channel": 5}, "channel is not a whole number from 1 to 4"),
    ({"hold_s": 1e400}, "hold_s is not a number"),
    ({"setpoint_m": {"h2": 0.1, "h3": 0.1}}, "setpoint_m is not an object of h2 and h4 values"),
    ({"steps": [{"flows_m3s": [0, 0], "hold_s": 1.0}]}, r"steps\[0\] is not an object of flows_m3s"),
    ({"steps": {"hold_s": 1.0}}, "steps is not an array"),
    ({"colour": "red"}, "has the field 'colour', which no event kind has"),
])
def test_a_malformed_payload_is_one_error_that_names_it(tmp_path, data, words):
    log = tmp_path / "bad.mcap"
    _raw_event_log(log, {"t_s": 0.0, "kind": "experiment_step", "detail": "x", "data": data})
    with pytest.raises(QtsdError, match=rf"the /qtsd/event message at 0 ns: the data of a \"experiment_step\" "
                                        rf"event {words}"):
        read_run(log)
    # the command's own code, in this process (as tests/helpers/fuzz_toml.py runs it): a process a case was 2 s
    code, out, err, escaped = run_cli(["export", str(log), "--csv", str(tmp_path / "csv")])
    assert escaped is None and code == 2 and err.count("\n") == 1 and "Traceback" not in err, escaped or err
    assert err.startswith("qtsd export: ") and "experiment_step" in err, err


@pytest.mark.slow
def test_export_writes_the_data_fields_as_columns(tmp_path):
    log = tmp_path / "events.mcap"
    with Recorder(log, 0, META) as rec:
        rec.event(0.0, "start", "dry run")
        rec.event(0.0, "experiment_start", *experiment_start("gamma-steps", [((6e-6, 5e-6), 300.0),
                                                                             ((0.0, 8.125e-6), 450.5)]))
        rec.event(300.0, "experiment_step", *experiment_step("gamma-steps", 1, (0.0, 8.125e-6), 450.5))
        (e,) = [x for x in _scenario_events() if x.kind == "sensor_bias"]
        rec.event(e.at_s, e.kind, *scenario_event(e))
    code, _, err = _cli("export", log, "--csv", tmp_path / "csv")
    assert code == 0, err
    with open(tmp_path / "csv" / "event.csv", newline="") as f:
        reader = csv.DictReader(f)
        rows = list(reader)
    assert reader.fieldnames[:3] == ["t_s", "kind", "detail"]
    start, step, bias = rows[1], rows[2], rows[3]
    assert rows[0]["data.name"] == "" and rows[0]["detail"] == "dry run"  # no data: empty cells
    assert start["data.name"] == "gamma-steps" and float(start["data.steps_2.flows_m3s.pump_b"]) == 8.125e-6
    assert float(start["data.steps_2.hold_s"]) == 450.5 and float(start["data.steps_1.flows_m3s.pump_a"]) == 6e-6
    assert start["data.step"] == "" and start["data.flows_m3s.pump_a"] == ""
    assert step["data.step"] == "1" and float(step["data.flows_m3s.pump_b"]) == 8.125e-6
    assert float(step["data.flows_m3s.pump_a"]) == 0.0 and step["data.steps_1.hold_s"] == ""
    assert bias["data.channel"] == "1" and float(bias["data.bias_m"]) == -0.0125 and bias["data.name"] == ""
    assert not any(c == "data" for c in reader.fieldnames)  # never the object as one cell
    # every detail a sentence: none is JSON
    for r in rows:
        with pytest.raises(ValueError):
            json.loads(r["detail"])


@pytest.mark.slow
def test_a_replayed_log_keeps_the_events_data(tmp_path):
    # replay writes the recorded events again from the records (flows as lists): they go back per pump
    log, again = tmp_path / "pump-a.mcap", tmp_path / "again.mcap"
    assert _cli("rehearse", "pump-a", "--log", log)[0] == 0
    code, _, err = _cli("replay", log, "--log", again)
    assert code == 0, err
    recorded, replayed = read_run(log).events, read_run(again).events
    assert [(e["kind"], e["detail"], e.get("data")) for e in replayed] == \
        [(e["kind"], e["detail"], e.get("data")) for e in recorded]
    steps = [e["data"] for e in replayed if e["kind"] == "experiment_step"]
    assert len(steps) == 6 and steps[1]["flows_m3s"][0] > 0 and steps[1]["flows_m3s"][1] == 0.0


def test_every_alarm_state_change_and_an_ack_read_back_as_fields(tmp_path):
    # ISA-18.2's A -> B -> D -> A (raised, cleared unseen, acknowledged) and A -> B -> C -> A, as the register makes them
    from qtsd.safety.alarms import AlarmRegister
    from qtsd.runtime.commands import Acknowledge

    made = []
    register = AlarmRegister(made.append)
    register.set("sensor_failed:h2", True, "h2 loop current 0.00 mA: NE43 failed sensor or wire")
    register.set("sensor_failed:h2", False, "")
    register.set("high:T1", True, lambda: "T1 at 0.1850 m, high alarm 0.18 m")
    made += register.acknowledge(None)
    register.set("high:T1", False, "")
    log = tmp_path / "alarms.mcap"
    ack = [("command", *command(Acknowledge(None))), ("command", *command(Acknowledge("high:T1")))]
    with Recorder(log, 0, META) as rec:
        for e in made:
            rec.event(5.0, *e, e.data)
        for kind, detail, data in ack:
            rec.event(6.0, kind, detail, data)
    run = read_run(log)
    got = [(e["kind"], e["data"]["alarm"], e["data"]["alarm_state"]) for e in run.events if e["kind"] != "command"]
    assert got == [("alarm", "sensor_failed:h2", "active_unacknowledged"),
                   ("alarm_cleared", "sensor_failed:h2", "cleared_unacknowledged"),
                   ("alarm", "high:T1", "active_unacknowledged"),
                   ("alarm_acknowledged", "high:T1", "active_acknowledged"),
                   ("alarm_acknowledged", "sensor_failed:h2", "normal"),
                   ("alarm_cleared", "high:T1", "normal")]
    assert run.events[0]["detail"] == "sensor_failed:h2: h2 loop current 0.00 mA: NE43 failed sensor or wire"
    assert [e["data"] for e in run.events[-2:]] == [{"command": "ack"}, {"command": "ack", "alarm": "high:T1"}]
