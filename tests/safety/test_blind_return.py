"""The blind-overflow cases when the transmitters come back (issue 19).

The shipped config/scenarios/blind-every-channel.toml (every loop open at 200 s, then T2's outlet
shut) and blind-t2-t4.toml (h2 and h4 open, then T4's outlet shut while T4 is blind) keep their loops
open to the end (tests/safety/test_blind.py). Here the same scenarios get their loops back, after
60 s and after 300 s, through `qtsd sim`: while a tank is blind its true level never reaches its
trip level; once measured again, the tank with the shut outlet fills until the high-high trip on its
measured level stops its pumps, which stays latched (nobody resets it), and no tank overflows.
"""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from qtsd.cli.main import main
from qtsd.config import Config
from qtsd.recording.reader import read_run
from qtsd.scenario import load_scenario
from qtsd.tools.replay import replay

SCENARIOS = Path(__file__).resolve().parents[2] / "config" / "scenarios"
CONFIG = Config()
TRIP_M = CONFIG.safety.trip_level_m
TOP_M = CONFIG.model.tank_height_m  # where the simulated tank overflows (and holds)
SHUT = {"blind-every-channel": 2, "blind-t2-t4": 4}  # the tank whose outlet is shut


@pytest.fixture(scope="module", params=[(n, d) for n in SHUT for d in (60.0, 300.0)], ids=lambda p: f"{p[0]}-{p[1]:.0f}s")
def run(request, tmp_path_factory):
    name, lost_s = request.param
    shipped = (SCENARIOS / f"{name}.toml").read_text()
    assert shipped.count("duration_s = 100000.0") == len([e for e in load_scenario(SCENARIOS / f"{name}.toml").event
                                                         if e.kind == "sensor_open"])
    path = tmp_path_factory.mktemp(name) / "scenario.toml"
    path.write_text(shipped.replace("duration_s = 100000.0", f"duration_s = {lost_s}"))  # the loops' losses end
    log = path.with_suffix(".mcap")
    assert main(["sim", str(path), "--log", str(log)]) == 0
    return name, read_run(log)


def test_while_a_tank_is_blind_its_true_level_stays_below_its_trip_level(run):
    _, r = run
    for cycle, plant in zip(r.cycles, r.plant):
        assert cycle["t_s"] == plant["t_s"]
        for i in range(4):
            if not math.isfinite(cycle["estimator_levels_m"][i]):
                assert plant["levels_m"][i] < TRIP_M[i], (cycle["t_s"], i)


def test_after_the_return_the_measured_trip_stops_the_shut_tank_and_nothing_overflows(run):
    name, r = run
    highest = [max(p["levels_m"][i] for p in r.plant) for i in range(4)]
    assert all(h < TOP_M for h in highest), highest
    end = r.cycles[-1]
    assert all(math.isfinite(h) for h in end["estimator_levels_m"])  # every channel trusted again
    shut = SHUT[name]
    assert f"high_high:T{shut}" in end["trips"] and not [t for t in end["trips"] if t.startswith("trip_blind")]
    assert not any(e["kind"] == "trip_reset" for e in r.events)


def test_a_replay_gives_back_every_command(run):
    _, r = run
    report = replay(r)
    assert report.reproduced and report.compared == len(r.cycles)
