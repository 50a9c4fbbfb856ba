"""One run on a worker, in this process: its alarms, its reachability judgement, a run that raises."""

from __future__ import annotations

import pytest
import tomllib

from qtsd.campaign.worker import execute_run, execute_runs, setpoint_reachable
from qtsd.config import Config
from qtsd.recording.reader import read_run
from qtsd.scenario import parse_scenario

from conftest import ROOT, SHORT_SCENARIO  # at collection: later, `conftest` is the last folder's


@pytest.mark.slow
def test_alarms_raised_are_the_alarm_events_of_the_runs_own_log(tmp_path):
    scenario = tomllib.loads((ROOT / "config" / "scenarios" / "sensor-faults.toml").read_text())
    row = execute_run("r000000", scenario, {}, logs=True)
    assert row["status"] == "ok", row["error"]
    log = tmp_path / "run.mcap"
    log.write_bytes(row.pop("_log"))
    raised = [e for e in read_run(log).events if e["kind"] == "alarm"]  # one /qtsd/event per alarm coming on
    assert row["alarms_raised"] == len(raised) > 0


def test_a_run_that_raises_is_a_failed_row_with_its_error():
    row = execute_run("r000009", {"duration_s": 400.0, "plant": {"gamma_a": 2.0}}, {})
    assert row["status"] == "failed" and "gamma_a" in row["error"] and row["run_id"] == "r000009"


def test_a_tasks_runs_are_each_the_row_of_that_run_alone_and_a_failed_one_stops_none():
    base = tomllib.loads(SHORT_SCENARIO)
    noisy = {**base, "seed": 3, "plant": {**base["plant"], "gamma_a": 0.3}}
    bad = {"duration_s": 400.0, "plant": {"gamma_a": 2.0}}
    batch = [("r000000", base, {}), ("r000001", bad, {}), ("r000002", noisy, {"controller": {"horizon": 20}}),
             ("r000003", base, {})]
    rows = execute_runs(batch)
    alone = [execute_run(*run) for run in batch]
    for row in (*rows, *alone):
        assert row.pop("wall_s") > 0
    assert rows == alone and [r["status"] for r in rows] == ["ok", "failed", "ok", "ok"]
    # the same run twice in a task: the same figures (nothing of a run is left over for the next)
    assert {**rows[0], "run_id": None} == {**rows[3], "run_id": None} != {**rows[2], "run_id": None}


def test_reachability_with_a_leak_from_an_upper_tank():
    """Eq. (1) at rest: a leak from T1 takes water before it reaches T2, so pump A must give more.

    The Table II setpoint (93.5, 67.5 mm) needs about 10.3 and 5.5 ml/s (eq. 5) of the 13.85 the limits allow. A hole of
    1e-12 m2 changes nothing; one of 8e-6 m2 (as large as the T1-T2 wall hole) drains about
    8e-6 * sqrt(2 * 9.8 * 0.1) = 11 ml/s more from T1, which pump A (60 % of it to T1) cannot add.
    """
    config = Config()
    sp = (0.0935, 0.0675)

    def with_leak(area_m2):
        return parse_scenario({"duration_s": 400.0, "plant": {"gamma_a": 0.4, "gamma_b": 0.35},
                               "event": [{"kind": "leak", "at_s": 100.0, "tank": 1, "area_m2": area_m2}]})

    assert setpoint_reachable(*sp, with_leak(1e-12), config, 50.0) is True  # before the leak
    assert setpoint_reachable(*sp, with_leak(1e-12), config, 200.0) is True
    assert setpoint_reachable(*sp, with_leak(8e-6), config, 50.0) is True
    assert setpoint_reachable(*sp, with_leak(8e-6), config, 200.0) is False


def test_reachability_is_not_judged_with_a_wall_removed():
    scenario = parse_scenario({"duration_s": 400.0, "plant": {"wall_removed_t1_t2": True}})
    assert setpoint_reachable(0.0935, 0.0675, scenario, Config(), 0.0) is None
