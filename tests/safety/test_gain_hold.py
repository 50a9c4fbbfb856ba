"""The graded response to model_gain_mismatch (issue 19): hold the flows of the last measured steady state.

Before, the alarm gave the pumps the safe flows (0, 0 by default) and the gamma 0.6/0.6 plant drained
to empty. Now the pumps hold a flow pair and the tanks regulate themselves; the safe flows come only
once a trusted level leaves the level limits ([limits] level_min_m, level_max_m: 20 and 190 mm by
default). The issue's Done-when: the flipped plant is caught within 600 s, and no tank leaves the
level limits by more than 5 mm, either way.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from qtsd.config import Config
from qtsd.plant.physics import integrate, steady_state_levels
from qtsd.plant.signals import convert_channels
from qtsd.recording.reader import read_run
from qtsd.safety.hold import STEADY_RATE_M_S, STEADY_WINDOW_S, SteadyStates
from qtsd.safety.layer import SafetyLayer
from qtsd.sim.dry_run import run_scenario
from qtsd.scenario import load_scenario, parse_scenario
from qtsd.tools.replay import replay

CONFIG = Config()
LIMITS = CONFIG.limits
SCENARIOS = Path(__file__).resolve().parents[2] / "config" / "scenarios"
FLIPPED = CONFIG.model.tanks().with_changes(gamma_a=0.6, gamma_b=0.6)
STEADY_M3S = (8e-6, 8e-6)
# Flow pairs held 60 s each, the two pumps moving apart: what the check needs to see the split.
STEPS_M3S = [(11e-6, 6e-6), (6e-6, 10e-6), (12e-6, 11e-6), (7e-6, 5e-6), (10e-6, 9e-6), (8e-6, 8e-6)]


def volts_for_levels(levels_m):
    """What the 220 ohm shunts show for these levels (4 mA at 0 m, 20 mA at 0.25 m, the default calibration)."""
    return tuple((4e-3 + 16e-3 * h / 0.25) * 220.0 for h in levels_m)


def drive(wanted, cycles, plant=FLIPPED, layer=None, h=None, change_plant=None):
    """The layer in auto on eq. (1), no controller: ``wanted(k)`` is what auto asks for in cycle k.
    Returns the layer, its decisions and the true levels before each cycle."""
    layer = layer or SafetyLayer(CONFIG)
    h = tuple(steady_state_levels(STEADY_M3S, plant)) if h is None else h
    applied, decisions, levels = None, [], []
    for k in range(cycles):
        t = 4.0 * k
        if change_plant is not None:
            plant = change_plant(k, plant)
        raw = volts_for_levels(h)
        screened = layer.screen(t, raw, convert_channels(raw, CONFIG.sensors), applied)
        layer.track_blind(t, screened, applied or (0.0, 0.0))
        layer.settle(t, screened, screened)
        decision = layer.decide("auto", wanted(k), layer.last_levels_m, False)
        decisions.append(decision)
        levels.append(h)
        applied = decision.flows_m3s
        h = integrate(h, applied, plant, 4.0)
    return layer, decisions, np.array(levels)


def steady_then_steps(k):
    """Five minutes at a steady state, then flow steps: the steady state is confirmed, then the split seen."""
    return STEADY_M3S if k < 75 else STEPS_M3S[((k - 75) // 15) % len(STEPS_M3S)]


def test_the_pumps_hold_the_flows_of_the_last_confirmed_steady_state_and_the_plant_goes_back_there():
    layer, decisions, levels = drive(steady_then_steps, 600)
    raised = [k for k, d in enumerate(decisions) if "model_gain_mismatch" in d.alarms]
    assert raised, "the flipped plant raised nothing"
    first = raised[0]
    assert all(d.mode == "hold" and d.flows_m3s == pytest.approx(STEADY_M3S, abs=1e-15) for d in decisions[first:])
    assert any(kind == "alarm" and "hold 8.00 / 8.00 ml/s" in detail and "steady state confirmed" in detail
               for kind, detail in decisions[first].events)
    # The tanks regulate themselves: 20 minutes on, every level is back within 1 mm of the steady state.
    steady = steady_state_levels(STEADY_M3S, FLIPPED)
    assert np.max(np.abs(levels[-1] - steady)) < 1e-3
    assert np.all(levels >= LIMITS.level_min_m) and np.all(levels <= LIMITS.level_max_m)


def test_a_level_that_leaves_the_limits_while_held_gives_the_safe_flows_latched_until_manual():
    """The plant changes while the pumps hold: T4's outlet valve closed to half (6.7 -> 3.5 mm^2). T4 and
    T3 above it fill, T3 first past level_max_m, and from that cycle on the pumps get the safe flows,
    also once every level is back below (latched)."""
    shut_at = 200

    def shut_t4(k, plant):
        return plant.with_changes(outlet_areas_m2=(*plant.outlet_areas_m2[:3], 3.5e-6)) if k == shut_at else plant

    layer, decisions, levels = drive(steady_then_steps, 340, change_plant=shut_t4)
    first = next(k for k, d in enumerate(decisions) if "model_gain_mismatch" in d.alarms)
    assert first < shut_at and decisions[shut_at].mode == "hold"
    over = next(k for k, h in enumerate(levels) if max(h) > LIMITS.level_max_m)
    # The cycle that measures it (the reading before cycle k is levels[k]) gives the safe flows.
    assert all(d.mode == "hold" for d in decisions[first:over])
    safe = decisions[over:]
    assert all(d.mode == "safe" and d.flows_m3s == tuple(CONFIG.safety.safe_flows_m3s) for d in safe)
    assert "safe_state" in safe[0].alarms and "model_gain_mismatch" in safe[-1].alarms
    assert max(levels[-1]) < LIMITS.level_max_m  # back below, still safe: latched
    assert max(levels[over]) - LIMITS.level_max_m < 0.005  # caught within a cycle, not a tank later
    assert np.max(levels) < min(CONFIG.safety.trip_level_m)  # in time: no high-high trip is needed
    d = layer.decide("manual", (9e-6, 7e-6), layer.last_levels_m, False)  # the operator takes the pumps
    assert d.flows_m3s == (9e-6, 7e-6) and "model_gain_mismatch" not in d.alarms


def test_a_steady_state_is_confirmed_only_on_trusted_levels_that_stay_put():
    lo, hi = LIMITS.level_min_m, LIMITS.level_max_m
    blocks = int(STEADY_WINDOW_S / 4.0) + 1
    levels = (0.10, 0.09, 0.08, 0.07)

    def feed(rate_m_s=0.0, lost_at=None, auto=True, flows=(8e-6, 7e-6), h=levels):
        s = SteadyStates(lo, hi)
        for k in range(blocks):
            now = [x + rate_m_s * 4.0 * k for x in h]
            if k == lost_at:
                now[1] = float("nan")  # h2 not trusted this cycle
            s.add(4.0 * k, now, flows, auto)
        return s.confirmed

    t_s, mean_levels, flows = feed()
    assert t_s == STEADY_WINDOW_S and flows == pytest.approx((8e-6, 7e-6)) and mean_levels == pytest.approx(levels)
    assert feed(rate_m_s=0.5 * STEADY_RATE_M_S) is not None
    assert feed(rate_m_s=2.0 * STEADY_RATE_M_S) is None  # still moving: 2.4 mm a minute
    assert feed(lost_at=10) is None  # a level not trusted breaks the block
    assert feed(auto=False) is None
    assert feed(flows=(8e-6, 0.0)) is None  # a pump off
    assert feed(h=(0.10, 0.09, 0.08, hi + 0.001)) is None  # outside the level limits


@pytest.mark.parametrize("noise_m", [0.0, 0.0005], ids=["noise-free", "noise 0.5 mm"])
@pytest.mark.parametrize("kind", ["mpc", "lqr"])
def test_the_flipped_plant_is_caught_within_600_s_and_stays_within_the_level_limits(kind, noise_m, tmp_path):
    """wrong-gain-sign.toml (gamma 0.6/0.6 against the model's 0.25/0.25), both controllers, with and
    without noise; and the replay of its log reproduces every command of the controller."""
    data = load_scenario(SCENARIOS / "wrong-gain-sign.toml").model_dump()
    data["plant"]["sensor_noise_std_m"] = noise_m
    log = tmp_path / "flipped.mcap"
    summary = run_scenario(parse_scenario(data), CONFIG, kind, log_path=log)
    run = read_run(log)
    raised = [c["t_s"] for c in run.cycles if "model_gain_mismatch" in c["alarms"]]
    assert raised and raised[0] <= 600.0
    after = [c for c in run.cycles if c["t_s"] >= raised[0]]
    assert all(c["mode"] == "hold" and "model_gain_mismatch" in c["alarms"] for c in after)
    # The record carries the held flows: one pair, within the flow limits, every cycle of the hold.
    held = {tuple(c["pump_flow_m3s"]) for c in after}
    assert len(held) == 1
    (q1, q2), = held
    assert LIMITS.flow_min_m3s <= min(q1, q2) and max(q1, q2) <= LIMITS.flow_max_m3s
    # No tank's true level leaves the limits by more than 5 mm, either way (it did not leave them at all).
    assert summary.worst_level_violation_m <= 0.005
    assert np.min(summary.true_levels_m) >= LIMITS.level_min_m - 0.005
    report = replay(run)
    assert report.reproduced, report
