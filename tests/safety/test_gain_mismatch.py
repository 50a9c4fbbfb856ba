"""model_gain_mismatch: the measured split against the sign of the model's steady-state gain (issue 12).

The truth is eq. (1) (qtsd.plant.physics.integrate) with split ratios the model does not have.
gamma_a = gamma_b = 0.6 is a split the rig can reach (ERRATA.md: pump A feeds T1 and T4, pump B
T2 and T3), and makes 1 - gamma_a - gamma_b, the determinant of the split and the sign of the
steady-state gain from (q1, q2) to (h2, h4) by eq. (5)'s inverse, negative (-0.2) where the
default model's is +0.5. The Table II plant (0.40/0.35, +0.25) has the model's sign.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from qtsd.config import Config
from qtsd.plant.physics import integrate, steady_state_levels
from qtsd.plant.signals import convert_channels
from qtsd.recording.reader import read_run
from qtsd.safety.gain import GainSignCheck
from qtsd.safety.layer import SafetyLayer
from qtsd.sim.dry_run import run_scenario
from qtsd.scenario import load_scenario

CONFIG = Config()
SCENARIOS = Path(__file__).resolve().parents[2] / "config" / "scenarios"
# Flow pairs held 60 s each, within the limits of eq. (12), the two pumps moving apart.
STEPS_M3S = [(8e-6, 8e-6), (11e-6, 6e-6), (6e-6, 10e-6), (12e-6, 11e-6), (7e-6, 5e-6), (10e-6, 9e-6)]


def volts_for_levels(levels_m):
    """What the 220 ohm shunts show for these levels (4 mA at 0 m, 20 mA at 0.25 m, the default calibration)."""
    return tuple((4e-3 + 16e-3 * h / 0.25) * 220.0 for h in levels_m)


def open_loop(gamma_a, gamma_b, mode="auto", cycles=150):
    """The layer on a plant driven by flow steps (no controller): its decisions, cycle by cycle."""
    layer = SafetyLayer(CONFIG)
    plant = CONFIG.model.tanks().with_changes(gamma_a=gamma_a, gamma_b=gamma_b)
    h = tuple(steady_state_levels(STEPS_M3S[0], plant))
    applied, out = None, []
    for k in range(cycles):
        t = 4.0 * k
        raw = volts_for_levels(h)
        screened = layer.screen(t, raw, convert_channels(raw, CONFIG.sensors), applied)
        layer.settle(t, screened, screened)
        wanted = STEPS_M3S[(k // 15) % len(STEPS_M3S)]
        decision = layer.decide(mode, wanted, layer.last_levels_m, False)
        out.append(decision)
        applied = decision.flows_m3s
        h = integrate(h, applied, plant, 4.0)
    return layer, out


def test_the_split_is_measured_from_the_levels_and_the_flows():
    """GainSignCheck alone, on eq. (1): the gamma it reports are the plant's, whatever the model says."""
    for gamma in ((0.6, 0.6), (0.40, 0.35)):
        plant = CONFIG.model.tanks().with_changes(gamma_a=gamma[0], gamma_b=gamma[1])
        check = GainSignCheck(CONFIG.model.tanks(), 4.0)
        h = tuple(steady_state_levels(STEPS_M3S[0], plant))
        for k in range(100):
            q = STEPS_M3S[(k // 15) % len(STEPS_M3S)]
            h = integrate(h, q, plant, 4.0)
            check.add(4.0 * (k + 1), h, q)
        gamma_a, gamma_b, det, _ = check.last
        assert (gamma_a, gamma_b) == pytest.approx(gamma, abs=0.01)
        assert det == pytest.approx(1 - gamma[0] - gamma[1], abs=0.02)


def test_a_plant_whose_gain_has_the_other_sign_raises_the_alarm_and_the_pumps_hold_their_flows():
    layer, decisions = open_loop(0.6, 0.6)
    raised = [k for k, d in enumerate(decisions) if "model_gain_mismatch" in d.alarms]
    assert raised and raised[0] * 4.0 <= 360.0  # within a few minutes of plant time
    first = raised[0]
    assert any(kind == "alarm" and "model_gain_mismatch" in detail and "gamma_a 0.6" in detail
               for kind, detail in decisions[first].events)
    # From then on, in auto, the pumps hold a flow pair (flow steps every minute: no steady state was
    # confirmed, so the flows they had when the alarm came), latched; not the safe flows.
    held = decisions[first - 1].flows_m3s
    assert held != tuple(CONFIG.safety.safe_flows_m3s)
    assert all(d.flows_m3s == held and d.mode == "hold" for d in decisions[first:])
    assert all("model_gain_mismatch" in d.alarms for d in decisions[first:])


def test_a_plant_with_the_models_sign_raises_nothing():
    _, decisions = open_loop(0.40, 0.35)
    assert not any("model_gain_mismatch" in d.alarms for d in decisions)
    assert decisions[-1].flows_m3s == STEPS_M3S[(149 // 15) % len(STEPS_M3S)]


def test_manual_mode_hands_the_pumps_to_the_operator_and_clears_the_latch():
    layer, decisions = open_loop(0.6, 0.6)
    assert "model_gain_mismatch" in decisions[-1].alarms
    d = layer.decide("manual", (9e-6, 7e-6), layer.last_levels_m, False)
    assert d.flows_m3s == (9e-6, 7e-6)
    assert "model_gain_mismatch" not in d.alarms and ("alarm_cleared", "model_gain_mismatch") in d.events


def test_in_manual_mode_the_check_does_not_run():
    """The identification experiments rearrange the rig (outlets shut, walls out): no verdict there."""
    _, decisions = open_loop(0.6, 0.6, mode="manual")
    assert not any("model_gain_mismatch" in d.alarms for d in decisions)


def test_the_dry_run_of_the_gamma_06_plant_raises_it_and_nothing_overflows(tmp_path):
    """The Done-when of issue 12: the default model, a plant with gamma_a = gamma_b = 0.6, 0.5 mm noise."""
    scenario = load_scenario(SCENARIOS / "wrong-gain-sign.toml")
    assert (scenario.plant.gamma_a, scenario.plant.gamma_b) == (0.6, 0.6)
    summary = run_scenario(scenario, CONFIG, log_path=tmp_path / "g06.mcap")
    run = read_run(tmp_path / "g06.mcap")
    raised = [e["t_s"] for e in run.events if e["kind"] == "alarm" and e["detail"].startswith("model_gain_mismatch")]
    assert raised and raised[0] <= 400.0
    assert np.max(summary.true_levels_m) < CONFIG.model.tank_height_m  # no tank overflows
    assert summary.worst_flow_violation_m3s == 0.0  # every running pump within the flow limits
    after = [c for c in run.cycles if c["t_s"] > raised[0]]
    assert after and all(c["mode"] == "hold" and "model_gain_mismatch" in c["alarms"] for c in after)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["paper-table2", "leak-and-valve", "sensor-faults", "fault-drill",
                                  "unreachable-setpoint", "priority-h2"])
def test_no_shipped_scenario_raises_it(name, tmp_path):
    scenario = load_scenario(SCENARIOS / f"{name}.toml")
    run_scenario(scenario, CONFIG, log_path=tmp_path / "run.mcap")
    run = read_run(tmp_path / "run.mcap")
    assert not any("model_gain_mismatch" in c.get("alarms", []) for c in run.cycles)


def test_a_level_not_measured_restarts_the_window():
    """A failed transmitter leaves a pair's balance unknown: the fit starts again once all four read."""
    plant = CONFIG.model.tanks().with_changes(gamma_a=0.6, gamma_b=0.6)

    def verdicts(lose_h2_every):
        check = GainSignCheck(CONFIG.model.tanks(), 4.0)
        h = tuple(steady_state_levels(STEPS_M3S[0], plant))
        out = []
        for k in range(150):
            q = STEPS_M3S[(k // 15) % len(STEPS_M3S)]
            h = integrate(h, q, plant, 4.0)
            lost = lose_h2_every and k % lose_h2_every == lose_h2_every - 1
            out.append(check.add(4.0 * (k + 1), (h[0], float("nan"), h[2], h[3]) if lost else h, q))
        return out

    assert any(verdicts(0))  # the same plant and flows, every level read: raised
    assert not any(verdicts(60))  # h2 lost once every 4 minutes: a 300 s window never fills
