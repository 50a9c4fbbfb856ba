"""The operator's state machine and the reconnect policy, in-process on a virtual clock.

The real runner, control cycle, safety layer and simulated plant, with no
daemon, no socket and no subprocess: a request is a dict handed to
Operator.handle (as the control socket hands it one line), the plant time is
the virtual clock's. The rules are docs/operating.md's (setpoint,
mode, experiment, reset) and the control protocol's (qtsd.runtime.commands).
"""

from __future__ import annotations

import json
import math

import pytest

from drivers.sim import SimDriver
from qtsd.config import Config
from qtsd.control import build_controller
from qtsd.runtime.cycle import ControlCycle
from qtsd.mode import Mode
from qtsd.runtime.clock import VirtualClock
from qtsd.runtime.operator import Operator
from qtsd.runtime.reconnect import Reconnect
from qtsd.runtime.runner import Runner
from qtsd.scenario import DEFAULT_SCENARIO, parse_scenario

SETPOINT_M = (0.0935, 0.0675)
FLOWS_1 = (5e-6, 6e-6)
FLOWS_2 = (7e-6, 4.5e-6)


class Rig:
    """The daemon's loop without its OS shell: runner, operator, cycle and the simulated plant."""

    def __init__(self, scenario=DEFAULT_SCENARIO, reconnect: bool = False):
        self.config = config = Config()
        self.clock = VirtualClock(config.controller.period_s)
        self.driver = SimDriver(scenario, config, self.clock)
        self.driver.open()
        self.events: list[tuple[float, str, str, dict | None]] = []  # (t_s, kind, detail, data)
        self.records: list[dict] = []
        self.cycle = ControlCycle(config, self.driver, build_controller(config))
        self.operator = Operator(config, self.cycle.safety, self.emit, self.clock.plant_time_s,
                                 lambda: self.cycle.applied_flows_m3s, setpoint_m=SETPOINT_M)
        policy = Reconnect(config.safety.reopen_backoff_s) if reconnect else None
        self.runner = Runner(config, self.driver, self.cycle, self.clock, self.operator, self.emit,
                             reconnect=policy, observers=(lambda r, t, record, truth: self.records.append(record),))

    def emit(self, kind, detail, t_s=None, data=None):
        self.events.append((self.clock.t_s if t_s is None else t_s, kind, detail, data))

    def cycles(self, n: int) -> None:
        self.runner.run(self.runner.k + n)

    def ask(self, **request) -> dict:
        return self.operator.handle(request)

    def kinds(self, *kinds) -> list[tuple[float, str, str, dict | None]]:
        return [e for e in self.events if e[1] in kinds]


def test_a_setpoint_reaches_the_next_cycle_and_an_infeasible_one_is_refused_unchanged():
    rig = Rig()
    rig.cycles(2)
    assert rig.ask(cmd="setpoint", h2_m=0.1, h4_m=0.075) == {"ok": True, "setpoint_m": [0.1, 0.075]}
    assert rig.kinds("command")[-1][:2] == (4.0, "command")  # stamped with the plant time of the request
    refused = rig.ask(cmd="setpoint", h2_m=0.5, h4_m=0.075)
    assert refused["ok"] is False and "h2=0.5 m" in refused["error"] and "refused" in refused["error"]
    rig.cycles(1)
    assert rig.records[-1]["setpoint_m"] == [0.1, 0.075] and rig.records[-2]["setpoint_m"] == list(SETPOINT_M)


def test_manual_without_flows_is_bumpless_it_holds_what_the_pumps_got():
    rig = Rig()
    rig.cycles(10)
    got = rig.records[-1]["pump_flow_m3s"]
    reply = rig.ask(cmd="mode", mode="manual")
    assert reply["ok"] and reply["mode"] == "manual" and reply["flows_m3s"] == pytest.approx(got, rel=1e-12)
    rig.cycles(3)
    for r in rig.records[-3:]:
        assert r["mode"] == "manual" and r["pump_flow_m3s"] == pytest.approx(got, rel=1e-9)


def test_manual_without_flows_when_the_pumps_are_unknown_holds_the_safe_flows():
    rig = Rig()
    rig.cycles(1)
    rig.cycle.applied_flows_m3s = (math.nan, math.nan)  # a write failed: what the pumps get is not known
    assert rig.ask(cmd="mode", mode="manual")["flows_m3s"] == list(rig.config.safety.safe_flows_m3s)


def _experiment(rig: Rig) -> dict:
    return rig.ask(cmd="experiment", name="steps", steps=[{"flows_m3s": list(FLOWS_1), "hold_s": 8.0},
                                                           {"flows_m3s": list(FLOWS_2), "hold_s": 12.0}])


def test_an_experiment_steps_at_the_right_plant_times_and_logs_each_step():
    rig = Rig()
    rig.cycles(2)  # t = 0, 4: the request comes after the cycle at 4 s
    assert _experiment(rig) == {"ok": True, "experiment": "steps", "steps": 2, "duration_s": 20.0}
    rig.cycles(8)  # t = 8 .. 36
    ex = rig.kinds("experiment_start", "experiment_step", "experiment_end")
    assert [(t, kind) for t, kind, *_ in ex] == [(4.0, "experiment_start"), (8.0, "experiment_step"),
                                                (16.0, "experiment_step"), (28.0, "experiment_end")]
    assert ex[1][3] == {"name": "steps", "step": 0, "flows_m3s": list(FLOWS_1), "hold_s": 8.0}
    assert ex[2][3]["step"] == 1 and ex[3][3] == {"name": "steps", "why": "complete"}
    flows = {r["t_s"]: tuple(r["pump_flow_m3s"]) for r in rig.records}
    assert all(flows[t] == pytest.approx(FLOWS_1, rel=1e-3) for t in (8.0, 12.0))
    assert all(flows[t] == pytest.approx(FLOWS_2, rel=1e-3) for t in (16.0, 20.0, 24.0, 28.0, 32.0))
    assert rig.operator.experiment is None and rig.operator.mode == Mode.MANUAL  # held at the last step


def test_a_mode_command_cancels_a_running_experiment():
    rig = Rig()
    rig.cycles(1)
    _experiment(rig)
    rig.cycles(2)
    assert rig.ask(cmd="mode", mode="auto")["mode"] == "auto"
    end = rig.kinds("experiment_end")
    assert [d["why"] for *_, d in end] == ["cancelled by a mode command"]
    assert rig.events[-1][1] == "command" and rig.events[-1][3]["command"] == "mode"  # the end first, then the command
    rig.cycles(4)
    assert rig.kinds("experiment_step")[-1][0] == 4.0  # no step after the cancel
    assert rig.records[-1]["mode"] == "auto" and rig.operator.manual_flows_m3s is None


def test_a_trip_reset_is_refused_while_the_tank_is_high_and_accepted_once_below_the_deadband():
    high = parse_scenario({"plant": {"initial_levels_m": [0.10, 0.197, 0.05, 0.03]}})
    rig = Rig(high)
    rig.cycles(1)
    assert rig.records[-1]["trips"] == ["high_high:T2"]
    below = rig.config.safety.trip_level_m[1] - rig.config.safety.trip_deadband_m
    refused = rig.ask(cmd="reset", tank="T2")
    assert refused["ok"] is False and f"a trip resets only below {below:.4f} m" in refused["error"]
    assert not rig.kinds("command")  # a refused request changes nothing and logs no command
    for _ in range(200):  # the feeding pumps are stopped: T2 drains
        rig.cycles(1)
        if rig.records[-1]["levels_m"][1] < below - 0.002:
            break
    assert rig.ask(cmd="reset", tank="T2") == {"ok": True, "done": "trip on T2 reset"}
    rig.cycles(1)
    assert rig.records[-1]["trips"] == [] and rig.kinds("trip_reset")


def test_the_status_says_what_the_operator_asked_for_as_json():
    rig = Rig()
    rig.cycles(1)
    _experiment(rig)
    rig.cycles(1)
    status = json.loads(json.dumps(rig.ask(cmd="status")))
    assert status["ok"] and status["mode"] == "manual" and status["experiment"] == "steps"
    assert status["manual_flows_m3s"] == list(FLOWS_1) and status["setpoint_m"] == list(SETPOINT_M)
    assert status["t_s"] == 4.0 and status["trips"] == []
    assert rig.ask(cmd="nonsense")["error"].startswith("unknown cmd 'nonsense'")


def test_the_reconnect_back_off_doubles_to_its_limit_and_starts_again_after_a_healthy_cycle():
    policy = Reconnect((1.0, 4.0))
    assert policy.open and not policy.due(100.0)
    assert policy.closed(10.0) == 1.0 and not policy.due(10.5) and policy.due(11.0)
    assert [policy.failed(t) for t in (11.0, 13.0, 17.0, 21.0)] == [2.0, 4.0, 4.0, 4.0]
    assert policy.reopen_at_s == 25.0
    policy.reopened()
    policy.healthy()
    assert policy.open and policy.closed(30.0) == 1.0


def test_a_failing_daq_is_closed_and_reopened_on_the_plant_clock():
    failing = parse_scenario({"event": [{"kind": "daq_error", "at_s": 8.0, "duration_s": 10.0}]})
    rig = Rig(failing, reconnect=True)
    rig.cycles(10)  # t = 0 .. 36
    driver = [(t, kind) for t, kind, *_ in rig.kinds("driver_closed", "reconnect", "reconnect_failed")]
    # read fails at 8 s: closed, 1 s back-off; reopened at 12 s (the next cycle at or after 9 s), the read
    # fails again: closed with 2 s; reopened at 16 s, fails: 4 s; reopened at 20 s: the error is over
    assert driver == [(8.0, "driver_closed"), (12.0, "reconnect"), (12.0, "driver_closed"), (16.0, "reconnect"),
                      (16.0, "driver_closed"), (20.0, "reconnect")]
    assert [d for t, k, d, _ in rig.kinds("driver_closed")][1].endswith("reopening in 2 s")
    assert all(r["mode"] == "safe" for r in rig.records if 8.0 <= r["t_s"] < 20.0)
    assert rig.records[-1]["mode"] == "auto" and rig.records[-1]["fault"] is None


# What docs/commands.md's `qtsd ctl` row promises an experiment's name is: letters, digits, . _ -, the first a
# letter or a digit, 1-64 of them. Refused: OWASP's formula triggers (CSV Injection) and the red team's two.
NAMES_REFUSED = ['=HYPERLINK("http://127.0.0.1:1/x?"&A1,"open")', '@SUM(1+1)*cmd|"/C calc"!A0', "+1", "-x",
                 "\tx", "\rx", "x\n", "\uff1dx", "a b", "a;b", "a,b", 'a"b', "x'", "é", "", "a" * 65, 5, None]


@pytest.mark.parametrize("name", NAMES_REFUSED, ids=[repr(n)[:20] for n in NAMES_REFUSED])
def test_an_experiment_name_outside_the_safe_alphabet_is_refused_with_one_message_and_nothing_logged(name):
    rig = Rig()
    rig.cycles(1)
    reply = rig.ask(cmd="experiment", name=name, steps=[{"flows_m3s": list(FLOWS_1), "hold_s": 8.0}])
    assert reply["ok"] is False and reply["error"].startswith("experiment: name ")
    assert "refused" in reply["error"] and "A-Z a-z 0-9 . _ -" in reply["error"] and "\n" not in reply["error"]
    assert not rig.kinds("experiment_start") and rig.operator.mode == Mode.AUTO


@pytest.mark.parametrize("name", ["drain-a2", "wall-a1", "pump-a", "steady-states", "gamma-steps", "run_2.b",
                                  "7", "a" * 64])
def test_the_readme_s_experiment_names_are_accepted(name):
    rig = Rig()
    rig.cycles(1)
    assert rig.ask(cmd="experiment", name=name, steps=[{"flows_m3s": list(FLOWS_1), "hold_s": 8.0}])["ok"]


def test_the_readme_s_refusal_of_a_formula_for_a_name_is_the_reply():
    rig = Rig()
    rig.cycles(1)
    reply = rig.ask(cmd="experiment", name="=1+1", steps=[{"flows_m3s": [0.0, 0.0], "hold_s": 300.0}])
    assert reply["error"] == ("experiment: name '=1+1' refused: character 1 is '='; a name is 1-64 characters of "
                              "A-Z a-z 0-9 . _ -, the first a letter or a digit")


def test_no_other_request_takes_text_into_the_log():
    """docs/operating.md: every request but an experiment's name takes numbers or a fixed word, so a formula in any
    other field is refused and logs nothing."""
    formula = '=HYPERLINK("http://127.0.0.1:1/x?"&A1,"open")'
    rig = Rig()
    rig.cycles(1)
    before = list(rig.events)
    for request in ({"cmd": formula}, {"cmd": "mode", "mode": formula}, {"cmd": "reset", "tank": formula},
                    {"cmd": "setpoint", "h2_m": formula, "h4_m": 0.07}, {"cmd": "status", formula: 1},
                    {"cmd": "mode", "mode": "manual", "flows_m3s": [formula, 0.0]},
                    {"cmd": "experiment", "name": "ok", "steps": [{"flows_m3s": [0.0, 0.0], "hold_s": formula}]},
                    {"cmd": "ack", "alarm": formula}):  # an ack names an alarm on the list, or is refused
        assert rig.operator.handle(request)["ok"] is False, request
    assert rig.events == before


# -- alarms: ISA-18.2 states and the operator's acknowledgement --------------------------------------------
# The states and transitions of ANSI/ISA-18.2-2016's alarm state transition diagram (IEC 62682), A-D:
# normal, active unacknowledged, active acknowledged, returned to normal (cleared) unacknowledged;
# the sequence of OPC UA Part 9 Annex B.1: active, acknowledged, inactive; active, inactive, acknowledged.
OPEN_H2 = {"event": [{"kind": "sensor_open", "at_s": 8.0, "channel": 2, "duration_s": 12.0}]}


def _alarm_events(rig, key):
    return [(t, kind, d["alarm_state"]) for t, kind, _, d in rig.kinds("alarm", "alarm_cleared", "alarm_acknowledged")
            if d and d["alarm"] == key]


def test_an_alarm_whose_cause_cleared_stays_listed_until_acknowledged_and_every_change_is_an_event():
    rig = Rig(parse_scenario(OPEN_H2))
    rig.cycles(8)  # t = 0 .. 28: open 8-20 s, read again from 20 s
    key = "sensor_failed:h2"
    assert _alarm_events(rig, key) == [(8.0, "alarm", "active_unacknowledged"),
                                       (20.0, "alarm_cleared", "cleared_unacknowledged")]
    assert key not in rig.records[-1]["alarms"] and key in rig.records[-1]["unacknowledged"]
    listed = rig.ask(cmd="status")["alarm_list"]
    assert listed[0]["alarm"] in rig.records[-1]["unacknowledged"]  # what waits for the operator comes first
    row = next(r for r in listed if r["alarm"] == key)
    assert row["state"] == "cleared_unacknowledged" and row["raised_t_s"] == 8.0 and row["cleared_t_s"] == 20.0
    assert "NE43" in row["detail"]  # why it was raised, kept after its cause cleared
    reply = rig.ask(cmd="ack", alarm=key)
    assert reply == {"ok": True, "acknowledged": [key]}
    assert _alarm_events(rig, key)[-1] == (28.0, "alarm_acknowledged", "normal")
    assert rig.kinds("command")[-1][3] == {"command": "ack", "alarm": key}  # the operator's act, in the log
    rig.cycles(1)
    assert key not in rig.records[-1]["unacknowledged"] and key not in [r["alarm"] for r in rig.ask(cmd="status")["alarm_list"]]


def test_an_acknowledged_active_alarm_goes_to_normal_when_its_cause_clears_and_a_new_one_waits_again():
    rig = Rig(parse_scenario({"event": [{"kind": "sensor_open", "at_s": 8.0, "channel": 2, "duration_s": 8.0},
                                        {"kind": "sensor_open", "at_s": 40.0, "channel": 2, "duration_s": 8.0}]}))
    key = "sensor_failed:h2"
    rig.cycles(3)  # t = 0, 4, 8
    assert rig.ask(cmd="ack", alarm=key)["acknowledged"] == [key]
    rig.cycles(1)
    assert key in rig.records[-1]["alarms"] and key not in rig.records[-1]["unacknowledged"]  # C
    again = rig.ask(cmd="ack", alarm=key)
    assert again["ok"] is False and f"'{key}' is already acknowledged" in again["error"]
    rig.cycles(8)  # cleared at 16 s, raised again at 40 s
    assert _alarm_events(rig, key) == [(8.0, "alarm", "active_unacknowledged"),
                                       (8.0, "alarm_acknowledged", "active_acknowledged"),
                                       (16.0, "alarm_cleared", "normal"),
                                       (40.0, "alarm", "active_unacknowledged")]


def test_an_alarm_that_comes_back_before_it_was_acknowledged_is_active_unacknowledged_again():
    rig = Rig(parse_scenario({"event": [{"kind": "sensor_open", "at_s": 8.0, "channel": 2, "duration_s": 8.0},
                                        {"kind": "sensor_open", "at_s": 28.0, "channel": 2, "duration_s": 8.0}]}))
    rig.cycles(9)
    key = "sensor_failed:h2"
    assert [k for _, k, s in _alarm_events(rig, key)] == ["alarm", "alarm_cleared", "alarm"]  # D -> B: a re-alarm
    assert rig.ask(cmd="ack")["acknowledged"] == rig.records[-1]["unacknowledged"]  # all of them
    assert _alarm_events(rig, key)[-1][2] == "active_acknowledged"


def test_an_ack_of_an_unknown_alarm_names_it_and_changes_nothing():
    rig = Rig(parse_scenario(OPEN_H2))
    rig.cycles(4)
    before = list(rig.events)
    reply = rig.ask(cmd="ack", alarm="sensor_failed:h7")
    assert reply["ok"] is False and "'sensor_failed:h7' is not an alarm on the list" in reply["error"]
    assert "sensor_failed:h2" in reply["error"]  # and it says which ones are
    bad = rig.ask(cmd="ack", alarm=42)
    assert bad["ok"] is False and bad["error"].startswith("ack: alarm must be an alarm's name") and "42" in bad["error"]
    assert rig.events == before
    quiet = Rig()
    quiet.cycles(1)
    assert quiet.ask(cmd="ack") == {"ok": True, "acknowledged": [], "note": "no alarm was waiting for an acknowledgement"}


def test_manual_flows_that_a_latched_trip_overrides_get_a_reply_that_says_so():
    high = parse_scenario({"plant": {"initial_levels_m": [0.10, 0.197, 0.05, 0.03]}})
    rig = Rig(high)
    rig.cycles(1)
    assert rig.records[-1]["trips"] == ["high_high:T2"]
    reply = rig.ask(cmd="mode", mode="manual", flows_m3s=list(FLOWS_1))
    # T2 is fed by pump B directly and by pump A through T1 (gamma_a < 1)
    assert reply["overridden"] == ("pump A stays stopped by high_high:T2 until the trip is reset (qtsd ctl reset); "
                                   "pump B stays stopped by high_high:T2 until the trip is reset (qtsd ctl reset)")
    rig.cycles(1)
    assert rig.records[-1]["pump_flow_m3s"] == [0.0, 0.0]
    assert "overridden" not in Rig().ask(cmd="mode", mode="manual", flows_m3s=list(FLOWS_1))
    upper = Rig(parse_scenario({"plant": {"initial_levels_m": [0.197, 0.10, 0.05, 0.03]}}))
    upper.cycles(1)
    assert upper.records[-1]["trips"] == ["high_high:T1"]  # T1 is fed by pump A alone
    assert upper.ask(cmd="mode", mode="manual", flows_m3s=list(FLOWS_1))["overridden"] == (
        "pump A stays stopped by high_high:T1 until the trip is reset (qtsd ctl reset)")


def test_a_mode_command_that_cancels_an_experiment_says_so_in_its_reply():
    rig = Rig()
    rig.cycles(1)
    _experiment(rig)
    rig.cycles(3)  # the first step began at 4 s, the second at 12 s
    reply = rig.ask(cmd="mode", mode="auto")
    assert reply["cancelled"] == "experiment steps cancelled by a mode command at step 2 of 2"
    assert "cancelled" not in rig.ask(cmd="mode", mode="auto")


# -- why the pumps run as they do (qtsd.safety.explain), from the records the status and the page read ----------
def _story(rig, record):
    from qtsd.safety.explain import pump_story

    m, lim = rig.config.model, rig.config.limits
    return pump_story(record, m.gamma_a, m.gamma_b, lim.flow_min_m3s, lim.flow_max_m3s)


def test_the_story_names_the_blind_trip_that_stopped_the_pumps_while_the_mode_still_says_auto():
    # h4 lost for longer than T4's blind-time budget: trip_blind:T4 stops what feeds T4 (A directly,
    # B through T3, which drains into T4), and the mode is still auto: "mode auto" alone would hide it
    rig = Rig(parse_scenario({"event": [{"kind": "sensor_open", "at_s": 8.0, "channel": 4, "duration_s": 400.0}]}))
    for _ in range(100):
        rig.cycles(1)
        if rig.records[-1]["trips"]:
            break
    r = rig.records[-1]
    assert r["trips"] == ["trip_blind:T4"] and r["mode"] == "auto" and r["pump_flow_m3s"] == [0.0, 0.0]
    assert _story(rig, r)["summary"] == "auto; pump A stopped by trip_blind:T4; pump B stopped by trip_blind:T4"
    # before it, filling the tanks from the default scenario's low start: both pumps at their upper limit
    assert _story(rig, rig.records[0])["summary"] == ("auto; pump A at its upper flow limit; "
                                                      "pump B at its upper flow limit")


def test_a_pump_at_its_flow_limit_is_marked_and_the_safe_state_says_why():
    rig = Rig(parse_scenario({"event": [{"kind": "daq_error", "at_s": 16.0, "duration_s": 8.0}]}))
    rig.cycles(1)
    top = rig.config.limits.flow_max_m3s
    rig.ask(cmd="mode", mode="manual", flows_m3s=[top, 5e-6])
    rig.cycles(2)  # t = 4, 8
    story = _story(rig, rig.records[-1])
    assert story["summary"] == "manual; pump A at its upper flow limit"
    assert [p["limit"] for p in story["pumps"]] == ["max", None]
    rig.ask(cmd="mode", mode="auto")
    rig.cycles(3)  # t = 12, 16 (the DAQ does not answer), 20
    failed = next(r for r in rig.records if r["t_s"] == 16.0)
    assert _story(rig, failed)["summary"].startswith("safe state (read failed: ")
