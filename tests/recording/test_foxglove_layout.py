"""The shipped Foxglove layout plots fields that the log really has, on the log's own time line."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import pytest

from qtsd.config import Config
from qtsd.recording.reader import read_run
from qtsd.recording.writer import TOPICS, VECTORS
from qtsd.scenario import DEFAULT_SCENARIO
from qtsd.sim.dry_run import run_scenario

LAYOUT = Path(__file__).resolve().parents[2] / "config" / "foxglove" / "qtsd-layout.json"
PATH = re.compile(r"^(?P<topic>/[a-z/]+)\.(?P<field>[a-z0-9_]+)\.(?P<key>[a-z0-9_]+)$")


def _leaves(node):
    if isinstance(node, str):
        return [node]
    return _leaves(node["first"]) + _leaves(node["second"])


@pytest.fixture(scope="module")
def layout():
    return json.loads(LAYOUT.read_text())


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    log = tmp_path_factory.mktemp("logs") / "run.mcap"
    run_scenario(DEFAULT_SCENARIO, Config(), "mpc", log)
    return read_run(log)


def _plot_paths(layout):
    return [p["value"] for pid, cfg in layout["configById"].items() if pid.startswith("Plot!") for p in cfg["paths"]]


def test_every_panel_is_placed_and_every_placed_panel_is_configured(layout):
    assert sorted(_leaves(layout["layout"])) == sorted(layout["configById"])
    assert {pid.split("!")[0] for pid in layout["configById"]} == {"Plot", "RawMessages"}


def test_every_plotted_path_is_a_field_of_its_channels_schema(layout):
    for value in _plot_paths(layout):
        if PATH.match(value) is None:
            float(value)  # a reference line (a limit): a plain number
            continue
        m = PATH.match(value)
        schema = TOPICS[m["topic"]]["properties"][m["field"]]
        assert schema["type"] == "object" and m["key"] in schema["properties"], value


def test_every_plotted_path_gives_a_number_from_a_real_log(layout, run):
    per_topic = {"/qtsd/cycle": run.cycles[10], "/qtsd/sim/plant": run.plant[10]}
    for value in _plot_paths(layout):
        m = PATH.match(value)
        if m:
            index = VECTORS[m["topic"]][m["field"]].index(m["key"])  # the record's list, in the keys' order
            v = per_topic[m["topic"]][m["field"]][index]
            assert isinstance(v, float) and math.isfinite(v), value


def test_the_level_panels_put_each_tank_against_its_own_setpoint(layout):
    t2 = [p["value"] for p in layout["configById"]["Plot!h2"]["paths"]]
    t4 = [p["value"] for p in layout["configById"]["Plot!h4"]["paths"]]
    assert "/qtsd/cycle.levels_m.h2" in t2 and "/qtsd/cycle.setpoint_m.h2" in t2
    assert "/qtsd/cycle.levels_m.h4" in t4 and "/qtsd/cycle.setpoint_m.h4" in t4
    # the reference lines are the default limits of eq. (12)
    pumps = {p["value"] for p in layout["configById"]["Plot!pumps"]["paths"]}
    lim = Config().limits
    assert {float(v) for v in pumps if not v.startswith("/")} == {lim.flow_min_m3s, lim.flow_max_m3s}
    # x is the log time: the recorder stamps each message at start + t_s, so no transform is needed
    assert all(cfg.get("xAxisVal") == "timestamp" for pid, cfg in layout["configById"].items()
               if pid.startswith("Plot!"))


def test_log_times_are_nanoseconds_since_the_epoch_at_start_plus_t_s(tmp_path):
    import time

    from mcap.reader import make_reader

    log = tmp_path / "t.mcap"
    before = time.time_ns()
    run_scenario(DEFAULT_SCENARIO, Config(), "mpc", log)
    with open(log, "rb") as f:
        stamps = [(json.loads(m.data)["t_s"], m.log_time, m.publish_time)
                  for _, c, m in make_reader(f).iter_messages(topics=["/qtsd/cycle"])]
    start = stamps[0][1]
    assert before <= start <= time.time_ns()  # wall-clock time of the start: Foxglove shows real dates
    for t_s, log_time, publish_time in stamps:
        assert log_time == publish_time == start + round(t_s * 1e9)
