"""The safety layer alone: pure rules, checked against the plant's piping and the configured limits."""

from __future__ import annotations

import math

import pytest

from qtsd.config import Config
from qtsd.plant.physics import level_derivatives, steady_state_levels
from qtsd.safety.layer import SafetyLayer, feeding_pumps
from qtsd.plant.signals import convert_channels

CONFIG = Config()
LIM = CONFIG.limits
OPERATING_FLOWS = (8.33e-6, 7.5e-6)


def volts_for_levels(levels_m):
    """What the 220 ohm shunts show for these levels (4 mA at 0 m, 20 mA at 0.25 m, the default calibration)."""
    return tuple((4e-3 + 16e-3 * h / 0.25) * 220.0 for h in levels_m)


def screen(layer, t_s, levels_m, flows=OPERATING_FLOWS):
    raw = volts_for_levels(levels_m)
    return layer.screen(t_s, raw, convert_channels(raw, CONFIG.sensors), flows)


def test_each_tank_is_fed_by_the_pumps_the_piping_says():
    # pump A: T1 (which drains into T2) and T4; pump B: T3 (which drains into T4) and T2
    assert feeding_pumps(0.25, 0.25) == ((0,), (0, 1), (1,), (0, 1))
    # all of A to T4 and all of B to T2: T1 and T3 get nothing, T2 only B, T4 only A
    assert feeding_pumps(1.0, 1.0) == ((), (1,), (), (0,))


def test_high_high_trip_stops_the_feeding_pumps_latches_and_resets_only_below_the_deadband():
    s = SafetyLayer(CONFIG)
    levels = [0.10, 0.196, 0.10, 0.07]
    d = s.decide("auto", (1e-5, 1e-5), levels, False)
    assert d.flows_m3s == (0.0, 0.0) and d.trips == ["high_high:T2"]
    assert any(kind == "trip" for kind, _ in d.events)
    # back below the trip level: still latched
    d = s.decide("auto", (1e-5, 1e-5), [0.10, 0.19, 0.10, 0.07], False)
    assert d.flows_m3s == (0.0, 0.0)
    with pytest.raises(ValueError, match="resets only below 0.1850"):
        s.reset_trip("T2", [0.10, 0.19, 0.10, 0.07])
    with pytest.raises(ValueError, match="no latched trip on T3"):
        s.reset_trip("T3", [0.10, 0.18, 0.10, 0.07])
    assert s.reset_trip("T2", [0.10, 0.18, 0.10, 0.07]) == "trip on T2 reset"
    d = s.decide("auto", (1e-5, 6e-6), [0.10, 0.18, 0.10, 0.07], False)
    assert d.flows_m3s == (1e-5, 6e-6) and d.trips == []


def test_a_trip_on_t3_stops_only_pump_b():
    s = SafetyLayer(CONFIG)
    d = s.decide("auto", (1e-5, 1e-5), [0.10, 0.10, 0.197, 0.07], False)
    assert d.flows_m3s == (1e-5, 0.0)


def test_every_command_is_clamped_to_the_flow_limits_and_nan_gets_the_safe_flow():
    s = SafetyLayer(CONFIG)
    levels = [0.1, 0.09, 0.08, 0.07]
    assert s.decide("auto", (2e-5, 1e-6), levels, False).flows_m3s == (LIM.flow_max_m3s, LIM.flow_min_m3s)
    assert s.decide("manual", (0.0, math.nan), levels, False).flows_m3s == (0.0, 0.0)


def test_safe_state_from_the_operator_and_after_repeated_solver_failures():
    s = SafetyLayer(Config.model_validate({"safety": {"safe_flows_m3s": [0.0, 5e-6]}}))
    levels = [0.1, 0.09, 0.08, 0.07]
    d = s.decide("safe", (1e-5, 1e-5), levels, False)
    assert (d.flows_m3s, d.mode) == ((0.0, 5e-6), "safe")
    n = CONFIG.safety.solver_fallback_cycles
    modes = [s.decide("auto", (1e-5, 1e-5), levels, True).mode for _ in range(n)]
    assert modes == ["auto"] * (n - 1) + ["safe"]
    assert "solver_fallback" in s.alarms
    assert s.decide("auto", (1e-5, 1e-5), levels, False).mode == "auto"


def test_a_failed_sensor_is_never_a_measurement():
    s = SafetyLayer(CONFIG)
    raw = (0.0,) + volts_for_levels([0.09, 0.08, 0.07])  # h1: 0 mA, an open loop
    out = s.screen(0.0, raw, convert_channels(raw, CONFIG.sensors), OPERATING_FLOWS)
    assert math.isnan(out[0]) and out[1:] == pytest.approx((0.09, 0.08, 0.07), abs=1e-9)
    assert "sensor_failed:h1" in s.alarms


def test_a_frozen_reading_is_stuck_after_the_configured_cycles():
    s = SafetyLayer(CONFIG)
    n = CONFIG.safety.stuck_cycles
    levels = [0.1, 0.09, 0.08, 0.07]
    outs = []
    for k in range(n):
        outs.append(screen(s, 4.0 * k, levels, None))  # no flows: the physics check is off
    assert all(not math.isnan(o[0]) for o in outs[:-1]) and all(math.isnan(h) for h in outs[-1])
    assert "sensor_stuck:h1" in s.alarms


def _steady(s, t_s, levels, cycles):
    """Feed a steady state of eq. (1) so the physics check has a history; returns the next time."""
    for _ in range(cycles):
        out = screen(s, t_s, levels)
        s.settle(t_s, out, levels)
        t_s += 4.0
    return t_s


def _moving_levels(levels, dt):
    rates = level_derivatives(levels, OPERATING_FLOWS, CONFIG.model.tanks())
    return [h + r * dt for h, r in zip(levels, rates)]


def test_a_one_cycle_spike_is_rejected_and_a_step_that_stays_is_accepted_the_cycle_after():
    s = SafetyLayer(CONFIG)
    levels = [0.12, 0.10, 0.09, 0.07]
    t = _steady(s, 0.0, levels, 3)
    # the physics allows a few mm per 4 s period; 20 mm is a broken reading
    predicted = _moving_levels(levels, 4.0)
    spike = list(predicted)
    spike[1] += 0.02
    out = screen(s, t, spike)
    assert math.isnan(out[1]) and "sensor_implausible:h2" in s.alarms
    s.settle(t, out, predicted)
    back = _moving_levels(predicted, 4.0)
    out = screen(s, t + 4, back)
    assert out[1] == pytest.approx(back[1], abs=1e-6) and "sensor_implausible:h2" not in s.alarms


def test_flows_that_do_not_match_the_levels_raise_a_flow_alarm_not_a_sensor_one():
    s = SafetyLayer(CONFIG)
    levels = [0.12, 0.10, 0.09, 0.07]
    t = _steady(s, 0.0, levels, 3)
    # pump A delivers nothing while the layer is told it runs: T1 falls 8-9 mm a cycle short of the physics
    tanks = CONFIG.model.tanks()
    true = list(levels)
    accepted = []
    for _ in range(3):
        rates = level_derivatives(true, (0.0, OPERATING_FLOWS[1]), tanks)
        true = [h + r * 4.0 for h, r in zip(true, rates)]
        out = screen(s, t, true)
        accepted.append(out[0])
        s.settle(t, out, true)
        t += 4.0
    assert "flow_mismatch:T1" in s.alarms and "pump A" in s.alarms["flow_mismatch:T1"]
    assert not math.isnan(accepted[-1])  # it is real water: the estimator gets it


def test_high_alarm_has_hysteresis_and_does_not_act():
    s = SafetyLayer(CONFIG)
    base = [0.10, 0.10, 0.10, 0.10]
    d = s.decide("auto", (1e-5, 1e-5), [0.191, 0.10, 0.10, 0.10], False)
    assert "high:T1" in d.alarms and d.flows_m3s == (1e-5, 1e-5)
    assert "high:T1" in s.decide("auto", (1e-5, 1e-5), [0.1895, 0.10, 0.10, 0.10], False).alarms
    assert "high:T1" not in s.decide("auto", (1e-5, 1e-5), base, False).alarms


def test_a_trip_level_above_the_tank_top_or_a_safe_flow_outside_the_limits_is_refused():
    from qtsd.config import parse_config
    from qtsd.errors import ConfigError

    with pytest.raises(ConfigError, match=r"safety.trip_level_m\[2\] \(0.21\) must lie between"):
        parse_config({"safety": {"trip_level_m": [0.195, 0.195, 0.21, 0.195]}})
    with pytest.raises(ConfigError, match=r"safe_flows_m3s\[1\] \(1e-06\) must be 0 \(pump off\) or within"):
        parse_config({"safety": {"safe_flows_m3s": [0.0, 1e-6]}})


def test_an_estimate_that_stays_away_from_the_measurements_asks_for_a_reset():
    s = SafetyLayer(CONFIG)
    measured = (0.12, 0.10, 0.09, 0.07)
    far = (0.12, 0.10 + 0.03, 0.09, 0.07)  # 30 mm beyond the 20 mm bound
    n = CONFIG.safety.divergence_cycles
    assert [s.settle(4.0 * k, measured, far) for k in range(n)] == [False] * (n - 1) + [True]
    assert not s.settle(4.0 * n, measured, measured)


def test_a_late_cycle_restarts_the_physics_check_instead_of_calling_every_reading_a_jump():
    s = SafetyLayer(CONFIG)
    levels = [0.12, 0.10, 0.09, 0.07]
    t = _steady(s, 0.0, levels, 3)
    # 40 s late (an overrun): one Euler step that long predicts nonsense; the real levels moved on
    later = _moving_levels(levels, 4.0)
    later[0] += 0.01
    out = screen(s, t + 40.0, later)
    assert not any(math.isnan(h) for h in out) and not any(k.startswith("sensor_implausible") for k in s.alarms)


# -- blind tanks (issue 10.1) --------------------------------------------------------------------------

NAN = math.nan


def _blind_run(s, measured, lost, flows, cycles, estimate):
    """Cycle 0 measures every tank; from cycle 1 the channels in ``lost`` are gone. Returns the decisions."""
    decisions = []
    for k in range(cycles):
        fed = [NAN if (k > 0 and i in lost) else h for i, h in enumerate(measured)]
        s.track_blind(4.0 * k, fed, flows)
        decisions.append(s.decide("auto", flows, [e if math.isnan(f) else f for f, e in zip(fed, estimate)], False))
    return decisions


def _first_cycle_at_or_past(level_m, rate_m_s, trip_m):
    """The first cycle k whose next period would take ``level_m`` (trusted at cycle 0) past the trip."""
    k = 0
    while level_m + rate_m_s * 4.0 * (k + 1) < trip_m:
        k += 1
    return k


def test_a_blind_t2_is_fed_until_all_its_inflow_with_no_outflow_would_reach_the_trip():
    # eq. (1): T2 gains gamma_b q_B directly and whatever T1 passes on; with T1's level measured and
    # steady, T1 passes on all it gets, (1 - gamma_a) q_A. No outflow is assumed (a closed valve). But T1
    # raises T2 no higher than T1 itself (0.12 m here): from there T2 gains only its own gamma_b q_B,
    # while T1 could still rise at its own inflow, so each period the bound may rise by both.
    m = CONFIG.model
    s = SafetyLayer(CONFIG)
    flows = (1e-5, 6e-6)
    levels = [0.12, 0.10, 0.09, 0.07]
    own, above = m.gamma_b * flows[1] / m.tank_areas_m2[1], (1 - m.gamma_a) * flows[0] / m.tank_areas_m2[0]
    trip = CONFIG.safety.trip_level_m[1]
    expected = 0
    while min(0.10 + (own + above) * 4.0 * expected, 0.12 + own * 4.0 * expected) + (own + above) * 4.0 < trip:
        expected += 1
    decisions = _blind_run(s, levels, {1}, flows, expected + 3, estimate=levels)  # the estimate never moves
    tripped = [k for k, d in enumerate(decisions) if d.trips]
    assert tripped[0] == expected and 30 < expected < 40  # two minutes: half a minute by volume alone
    d = decisions[expected]
    assert d.trips == ["trip_blind:T2"] and d.flows_m3s == (0.0, 0.0) and "trip_blind:T2" in d.alarms
    assert any(kind == "trip" and "not measured" in detail for kind, detail in d.events)
    assert all(dd.flows_m3s == flows for dd in decisions[:expected])
    with pytest.raises(ValueError, match="T2 is not measured"):
        s.reset_trip("T2")
    s.track_blind(4.0 * (expected + 3), [0.12, 0.18, 0.09, 0.07], flows)  # measured again, below 0.185 m
    assert s.reset_trip("T2") == "trip on T2 reset"
    assert s.decide("auto", flows, [0.12, 0.18, 0.09, 0.07], False).trips == []


def test_a_blind_t1_counts_only_its_own_share_of_pump_a_and_stops_only_pump_a():
    m = CONFIG.model
    s = SafetyLayer(CONFIG)
    flows = (1e-5, 6e-6)
    levels = [0.12, 0.10, 0.09, 0.07]
    expected = _first_cycle_at_or_past(0.12, (1 - m.gamma_a) * flows[0] / m.tank_areas_m2[0],
                                       CONFIG.safety.trip_level_m[0])
    decisions = _blind_run(s, levels, {0}, flows, expected + 2, estimate=levels)
    assert [k for k, d in enumerate(decisions) if d.trips][0] == expected
    assert decisions[expected].flows_m3s == (0.0, flows[1]) and decisions[expected].trips == ["trip_blind:T1"]


def test_losing_every_channel_is_the_safe_state_in_that_cycle():
    s = SafetyLayer(CONFIG)
    decisions = _blind_run(s, [0.12, 0.10, 0.09, 0.07], {0, 1, 2, 3}, (1e-5, 6e-6), 2,
                           estimate=[0.12, 0.10, 0.09, 0.07])
    assert decisions[0].mode == "auto"
    assert decisions[1].mode == "safe" and decisions[1].flows_m3s == tuple(CONFIG.safety.safe_flows_m3s)
    assert "no level channel is measured" in s.alarms["safe_state"]


def test_a_stopped_pump_feeds_no_budget_and_trips_nothing():
    # T2 blind with both pumps off: nothing to stop, so no trip latches (T1 may still drain into it).
    s = SafetyLayer(CONFIG)
    decisions = _blind_run(s, [0.12, 0.10, 0.09, 0.07], {1}, (0.0, 0.0), 30, estimate=[0.12, 0.10, 0.09, 0.07])
    assert all(not d.trips for d in decisions) and "blind:T2" in s.alarms


def test_an_unchanged_reading_is_stuck_only_when_eq1_says_the_level_moved():
    # The model's own steady state: eq. (1) says nothing moves, and the 16-bit reading repeats.
    flows, levels = OPERATING_FLOWS, list(steady_state_levels(OPERATING_FLOWS, CONFIG.model.tanks()))
    raw = volts_for_levels(levels)
    step_v = 5.0 / 2 ** 16  # the USB-4716's 16 bits over 0-5 V
    s = SafetyLayer(CONFIG)
    for k in range(10 * CONFIG.safety.stuck_cycles):
        out = s.screen(4.0 * k, raw, convert_channels(raw, CONFIG.sensors), flows, step_v)
        s.settle(4.0 * k, out, levels)
    assert not [a for a in s.alarms if a.startswith("sensor_stuck")]
    # Pump B 1 ml/s up: T3 should rise (1 - gamma_b) 1e-6 / A3 = 0.23 mm/s; its reading does not.
    t0 = 4.0 * k
    flagged = None
    for j in range(1, CONFIG.safety.stuck_cycles + 1):
        out = s.screen(t0 + 4.0 * j, raw, convert_channels(raw, CONFIG.sensors), (flows[0], flows[1] + 1e-6), step_v)
        s.settle(t0 + 4.0 * j, out, levels)
        if "sensor_stuck:h3" in s.alarms:
            flagged = j
            break
    assert flagged is not None and math.isnan(out[2])
