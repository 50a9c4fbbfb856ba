"""qtsd live's view of the alarms and the pumps, derived from the log alone (qtsd.live.state), as the page shows it.

The alarm states are ANSI/ISA-18.2-2016's (qtsd.safety.alarms): the record's ``alarms`` (active) and
``unacknowledged`` give each one; its events give why and when. A log of qtsd 0.1.0 has no
``unacknowledged``: its active alarms are shown as active, acknowledged or not unknown.
"""

from __future__ import annotations

import time
from pathlib import Path

import pytest

from qtsd.config import Config
from qtsd.live.follow import LogFollower
from qtsd.live.state import LiveState
from qtsd.sim.dry_run import run_scenario
from qtsd.scenario import parse_scenario

ROOT = Path(__file__).resolve().parents[2]
OLD_DRILL = ROOT / "tests" / "data" / "qtsd-0.1.0-drill.mcap"


def _follow(path: Path) -> LiveState:
    state = LiveState()
    follower = LogFollower(log_file=path, on_file=state.on_file, on_message=state.on_message)
    for _ in range(50):  # a finished file: read to its end
        follower.poll()
        time.sleep(0.02)
        if state.stopped:
            break
    follower.close()
    return state


def test_an_alarm_that_cleared_unacknowledged_is_listed_first_with_why_and_when(tmp_path):
    log = tmp_path / "run.mcap"
    scenario = parse_scenario({"duration_s": 200.0, "plant": {"sensor_noise_std_m": 0.0005},
                               "event": [{"kind": "sensor_open", "at_s": 40.0, "channel": 2, "duration_s": 20.0},
                                         {"kind": "sensor_bias", "at_s": 150.0, "channel": 1, "bias_m": 0.015}]})
    run_scenario(scenario, Config(), log_path=log)
    last = _follow(log).snapshot()["last"]
    rows = last["alarm_list"]
    states = [r["state"] for r in rows]
    assert states == sorted(states, key=["active_unacknowledged", "cleared_unacknowledged",
                                         "active_acknowledged"].index)  # what waits for the operator first
    row = next(r for r in rows if r["alarm"] == "sensor_failed:h2")
    assert row["state"] == "cleared_unacknowledged" and row["raised_t_s"] == 40.0 and row["cleared_t_s"] == 60.0
    assert "NE43" in row["detail"]
    assert "sensor_failed:h2" not in last["alarms"] and "sensor_failed:h2" in last["unacknowledged"]
    assert last["pumps"]["summary"] == "auto" and [p["limit"] for p in last["pumps"]["pumps"]] == [None, None]


def test_a_log_of_qtsd_0_1_0_shows_its_active_alarms_as_active_without_a_state_it_cannot_know():
    from qtsd.live.follow import LogMessage
    from qtsd.recording.reader import read_run

    run = read_run(OLD_DRILL)
    state = LiveState()
    for k, c in enumerate(run.cycles):  # up to the first cycle with an alarm (h2's sensor failed at 32 s)
        state.on_message(LogMessage("/qtsd/cycle", k, b"{}", c, float(k)))
        if c["alarms"]:
            break
    last = state.snapshot()["last"]
    assert "unacknowledged" not in state.last  # the field did not exist
    assert last["alarm_list"] == [{"alarm": "sensor_failed:h2", "state": "active", "detail": None, "raised_t_s": None}]


def test_a_pump_at_its_flow_limit_is_marked_in_the_pages_state(tmp_path):
    # The default scenario starts with low tanks: the controller asks for both pumps' upper flow limit
    log = tmp_path / "start.mcap"
    run_scenario(parse_scenario({"duration_s": 8.0}), Config(), log_path=log)
    last = _follow(log).snapshot()["last"]
    assert last["pump_flow_m3s"] == pytest.approx([Config().limits.flow_max_m3s] * 2, rel=1e-9)  # volts and back
    assert [p["limit"] for p in last["pumps"]["pumps"]] == ["max", "max"]
    assert last["pumps"]["summary"] == "auto; pump A at its upper flow limit; pump B at its upper flow limit"
