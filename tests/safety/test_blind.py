"""Blind pumping (issue 10.1): a tank whose level is not measured is fed only for its blind-time budget.

Run through `qtsd sim` on the shipped scenarios; the truth is the simulated plant's own levels
(/qtsd/sim/plant in the log), not anything the controller believes. The rule is docs/safety.md's
("What the safety layer does"): with every inflow and no outflow, the last trusted level must not
reach the trip level; losing every channel is the safe state at once.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from qtsd.cli.main import main
from qtsd.config import Config
from qtsd.recording.reader import read_run

SCENARIOS = Path(__file__).resolve().parents[2] / "config" / "scenarios"
CONFIG = Config()
TRIP_M = CONFIG.safety.trip_level_m
PERIOD_S = CONFIG.controller.period_s
LOST_S = 200.0  # both scenarios open their loops at 200 s


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    out = {}
    for name in ("blind-every-channel", "blind-t2-t4"):
        log = tmp_path_factory.mktemp(name) / "run.mcap"
        assert main(["sim", str(SCENARIOS / f"{name}.toml"), "--log", str(log)]) == 0
        out[name] = read_run(log)
    return out


def _highest_true_levels(run):
    return [max(p["levels_m"][i] for p in run.plant) for i in range(4)]


@pytest.mark.slow
@pytest.mark.parametrize("name", ["blind-every-channel", "blind-t2-t4"])
def test_no_tank_ends_above_its_trip_level(runs, name):
    # The trip level plus 5 mm is the tank's top (0.200 m), where the simulated tank overflows and
    # holds there, so "not above trip + 5 mm" alone cannot fail: the true level must not even reach
    # the trip level (the bound it is held under assumes no outflow at all).
    highest = _highest_true_levels(runs[name])
    assert all(h < trip for h, trip in zip(highest, TRIP_M)), highest
    assert runs[name].plant[-1]["t_s"] >= 2390.0  # the whole scenario ran


def test_losing_every_channel_is_the_safe_state_in_the_same_cycle(runs):
    cycles = runs["blind-every-channel"].cycles
    before = [c for c in cycles if c["t_s"] < LOST_S]
    after = [c for c in cycles if c["t_s"] >= LOST_S]
    assert before[-1]["mode"] == "auto" and before[-1]["pump_flow_m3s"][0] > 0
    assert after[0]["t_s"] == LOST_S and all(s == "failed" for s in after[0]["sensor_status"])
    assert all(c["mode"] == "safe" and c["pump_flow_m3s"] == list(CONFIG.safety.safe_flows_m3s) for c in after)
    assert "safe_state" in after[0]["alarms"]


def test_two_blind_tanks_are_fed_for_their_budget_then_tripped_blind(runs):
    run = runs["blind-t2-t4"]
    cycles = run.cycles
    last_seen = [c for c in cycles if c["t_s"] < LOST_S][-1]
    tripped = [c for c in cycles if c["trips"]]
    assert tripped, "the blind tanks were fed until the end"
    first = tripped[0]
    assert set(first["trips"]) <= {"trip_blind:T2", "trip_blind:T4"} and first["trips"]
    tank = first["trips"][0].split(":")[1]
    assert f"trip_blind:{tank}" in first["alarms"] and first["pump_flow_m3s"] == [0.0, 0.0]
    # Fed until then (the pumps ran blind for a while), and stopped for good after (latched).
    assert all(c["mode"] == "auto" and c["pump_flow_m3s"][0] > 0 for c in cycles if LOST_S <= c["t_s"] < first["t_s"])
    assert all(c["pump_flow_m3s"] == [0.0, 0.0] for c in cycles if c["t_s"] >= first["t_s"])
    # The budget, from eq. (1) with the configured split and no outflow (docs/safety.md, "The blind-time
    # budget"), worked out here from the log's measurements and pump flows: T4 gains gamma_a q_A and
    # what T3 passes on, (1 - gamma_b) q_B minus what T3 kept; and T3 raises T4 no higher than T3's
    # highest level since, so T4 also stays below max(h4, highest h3) + gamma_a Q_A / A4 (T2 alike
    # with T1 and pump B). The pumps stop in the last cycle before the lower of the two would pass
    # the trip level.
    m = CONFIG.model
    seen = [c for c in cycles if last_seen["t_s"] <= c["t_s"] <= first["t_s"]]
    own = {1: lambda q: m.gamma_b * q[1], 3: lambda q: m.gamma_a * q[0]}
    above_in = {1: lambda q: (1 - m.gamma_a) * q[0], 3: lambda q: (1 - m.gamma_b) * q[1]}

    def bound(i, k):  # T2 (i = 1) or T4 (i = 3) at seen[k], from the last reading at seen[0]
        u, area = i - 1, m.tank_areas_m2[i]
        flows = [c["pump_flow_m3s"] for c in seen[:k]]  # what the pumps had over each period up to seen[k]
        gained = sum(own[i](q) for q in flows) * PERIOD_S
        passed = sum(above_in[i](q) for q in flows) * PERIOD_S - m.tank_areas_m2[u] * (seen[k]["levels_m"][u] - seen[0]["levels_m"][u])
        highest_above = max(c["levels_m"][u] for c in seen[:k + 1])
        h = seen[0]["levels_m"][i]
        return min(h + (gained + passed) / area, max(h, highest_above) + gained / area)

    at_trip = max(bound(i, len(seen) - 1) for i in (1, 3))
    before = max(bound(i, len(seen) - 2) for i in (1, 3))
    assert before < TRIP_M[3] and at_trip < TRIP_M[3]
    # and they stop only when one more period of at most every inflow (gamma_a + 1 - gamma_b = 1 pump
    # at its limit into the pair) could take it there: within that rise of the trip level (1 mm for noise)
    full_rise_m = CONFIG.limits.flow_max_m3s * PERIOD_S / m.tank_areas_m2[3]
    assert at_trip >= TRIP_M[3] - full_rise_m - 1e-3, (at_trip, before)
    assert first["t_s"] - last_seen["t_s"] > 60.0  # fed blind for over a minute: T3 and T1 are measured
    trip_events = [e for e in run.events if e["kind"] == "trip"]
    assert trip_events and "not measured" in trip_events[0]["detail"]
