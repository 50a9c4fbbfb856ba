"""qtsd.safety.trips alone: trips, interlocks and level alarms, from the rules they implement.

- IEC 61511-1 (clause 11.2: a safety function brought to its safe state stays there until a deliberate
  reset; ARCHITECTURE.md "Safety"): a high-high trip on a measured level latches; only an operator
  resets it, and only on a measured level below the trip level minus the deadband.
- An interlock that acts because the tank cannot be seen holds while that lasts and gives the pumps
  back by itself once a trusted measurement shows the tank below the trip level minus the deadband
  (GUIDE.md, "Safe and available"); measured at the trip level, it is a latched trip.
- Level alarms with a deadband (ISA-18.2 / EEMUA 191: an alarm clears only once the value is back
  past its setpoint by the deadband, so a level sitting on the setpoint does not chatter).
- The piping (ERRATA.md): pump A feeds T1 (1 - gamma_a) and T4 (gamma_a), pump B T3 (1 - gamma_b) and
  T2 (gamma_b); T1 drains into T2, T3 into T4.
"""

from __future__ import annotations

import math

import pytest

from qtsd.config import Config
from qtsd.safety.alarms import AlarmRegister
from qtsd.safety.blind import BlindLevels
from qtsd.safety.trips import Trips, feeding_pumps

RULES = Config().safety  # trip 0.195 m, deadband 0.01 m, high alarm 0.19 m, low 0.015 m, alarm deadband 2 mm
FEEDERS = feeding_pumps(0.25, 0.25)
NAN = math.nan
MEASURED = lambda i: True  # noqa: E731 - every tank measured
BLIND = lambda i: False  # noqa: E731 - no tank measured


def make():
    events: list = []
    register = AlarmRegister(events.append)
    return Trips(RULES, FEEDERS, 4.0, register.set, events, register.active), register, events


def test_a_high_high_trip_on_a_measured_level_latches_until_an_operator_resets_it_below_the_deadband():
    trips, register, events = make()
    trips.judge([0.10, 0.196, 0.10, 0.07], MEASURED, register.active)
    assert trips.names() == ["high_high:T2"] and trips.tripped == {1}
    assert [k for k, _ in events if k == "trip"] == ["trip"]
    flows = [1e-5, 1e-5]
    trips.stop_fed(flows)
    assert flows == [0.0, 0.0]  # T2 is fed by B directly and by A through T1
    trips.judge([0.10, 0.150, 0.10, 0.07], MEASURED, register.active)  # far below: still latched
    assert trips.names() == ["high_high:T2"]
    with pytest.raises(ValueError, match="resets only below 0.1850"):
        trips.reset("T2", [0.10, 0.186, 0.10, 0.07])
    with pytest.raises(ValueError, match="not measured"):
        trips.reset("T2", [0.10, NAN, 0.10, 0.07])
    assert trips.reset("T2", [0.10, 0.184, 0.10, 0.07]) == "trip on T2 reset"
    assert trips.names() == [] and events[-1][0] == "trip_reset"


def test_a_reset_names_what_was_wrong():
    trips, _, _ = make()
    with pytest.raises(ValueError, match="unknown tank 'T9'"):
        trips.reset("T9", [0.1] * 4)
    with pytest.raises(ValueError, match="no latched trip on any tank"):
        trips.reset(None, [0.1] * 4)


def test_a_trip_on_t3_stops_only_pump_b_and_one_on_t1_only_pump_a():
    trips, register, _ = make()
    trips.judge([0.10, 0.10, 0.20, 0.07], MEASURED, register.active)
    flows = [1e-5, 1e-5]
    trips.stop_fed(flows)
    assert flows == [1e-5, 0.0]
    trips, register, _ = make()
    trips.judge([0.20, 0.10, 0.10, 0.07], MEASURED, register.active)
    flows = [1e-5, 1e-5]
    trips.stop_fed(flows)
    assert flows == [0.0, 1e-5]


def test_a_blind_interlock_releases_by_itself_once_measured_below_the_deadband():
    trips, register, events = make()
    trips.judge([0.10, 0.197, 0.10, 0.07], BLIND, register.active)  # T2's estimate at the trip level
    trips.blind_alarms()
    assert trips.names() == ["trip_blind:T2"] and "trip_blind:T2" in register.active
    trips.judge([0.10, 0.190, 0.10, 0.07], MEASURED, register.active)  # measured, but within the deadband
    assert trips.names() == ["trip_blind:T2"]
    trips.judge([0.10, 0.180, 0.10, 0.07], MEASURED, register.active)
    trips.blind_alarms()
    assert trips.names() == [] and "trip_blind:T2" not in register.active
    assert events[-1][0] == "alarm_cleared" and any(k == "trip_released" for k, _ in events)


def test_a_blind_interlock_measured_at_the_trip_level_becomes_a_latched_trip():
    trips, register, _ = make()
    trips.judge([0.10, 0.197, 0.10, 0.07], BLIND, register.active)
    trips.judge([0.10, 0.196, 0.10, 0.07], MEASURED, register.active)
    assert trips.names() == ["high_high:T2"]
    trips.judge([0.10, 0.150, 0.10, 0.07], MEASURED, register.active)
    assert trips.names() == ["high_high:T2"]  # latched now: no release by itself


def test_the_blind_budget_stops_the_pumps_before_the_bound_can_pass_the_trip_level():
    """T2 blind from 0.18 m: with both pumps full on, the bound rises at most at its inflow; the pumps stop
    in the cycle whose next period could carry it past the trip level (0.195 m), not later."""
    m = Config().model
    blind = BlindLevels(m.tank_areas_m2, m.gamma_a, m.gamma_b, m.tank_height_m)
    trips, register, events = make()
    flows_on = (13.85e-6, 13.85e-6)
    blind.update(0.0, [0.10, 0.18, 0.10, 0.07], [True] * 4, [False] * 4, flows_on)
    stopped_at = None
    for k in range(1, 200):
        blind.update(4.0 * k, [0.10, NAN, 0.10, 0.07], [False] * 4, [False] * 4, flows_on)
        flows = list(flows_on)
        trips.spend_blind_budget(flows, blind)
        if flows != list(flows_on):
            stopped_at = k
            break
        # with the budget left, the next period at these flows keeps the bound below the trip level
        assert blind.bound_m[1] + blind.rise_rate_m_s(1, flows_on) * 4.0 <= RULES.trip_level_m[1] + 1e-12
    assert stopped_at is not None and flows == [0.0, 0.0]
    assert trips.names() == ["trip_blind:T2"] and "blind:T2" in register.active
    assert blind.bound_m[1] < RULES.trip_level_m[1]


def test_level_alarms_clear_only_past_their_deadband():
    trips, register, _ = make()
    trips.judge([0.10, 0.191, 0.10, 0.07], MEASURED, register.active)
    assert "high:T2" in register.active
    trips.judge([0.10, 0.1885, 0.10, 0.07], MEASURED, register.active)  # below 0.19, within 2 mm
    assert "high:T2" in register.active
    trips.judge([0.10, 0.1875, 0.10, 0.07], MEASURED, register.active)
    assert "high:T2" not in register.active
    trips.judge([0.10, 0.10, 0.014, 0.07], MEASURED, register.active)
    trips.judge([0.10, 0.10, 0.0165, 0.07], MEASURED, register.active)
    assert "low:T3" in register.active
    trips.judge([0.10, 0.10, 0.0175, 0.07], MEASURED, register.active)
    assert "low:T3" not in register.active
    assert trips.names() == []  # alarms warn, they do not act


def test_an_unknown_level_judges_nothing():
    trips, register, events = make()
    trips.judge([NAN, NAN, NAN, NAN], BLIND, register.active)
    assert trips.names() == [] and not register.active and not events


def test_the_piping_gives_the_feeding_pumps():
    assert feeding_pumps(0.25, 0.25) == ((0,), (0, 1), (1,), (0, 1))
    # gamma_a 0: all of A to T1 (and on to T2); gamma_b 1: all of B to T2: T3 gets nothing, T4 only via T3
    assert feeding_pumps(0.0, 1.0) == ((0,), (0, 1), (), ())


def test_a_cycle_with_every_level_between_its_alarms_and_none_on_is_judged_as_tank_by_tank():
    # judge returns at once when no alarm is on, no interlock stands and every level lies strictly between
    # its low and high alarm (most cycles); any other cycle goes tank by tank. Random walks over the whole
    # range, the alarm, clear and trip levels themselves, NaN and blind tanks: the same alarms, events and
    # trips as a judge that always goes tank by tank.
    import random

    rng = random.Random(11)
    marks = [0.015, 0.017, 0.188, 0.19, 0.185, 0.195, NAN, 0.0, 0.2]
    for run in range(60):
        (quick, quick_register, quick_events), (full, full_register, full_events) = make(), make()
        full._quiet_m = ((math.inf, -math.inf),) * 4  # no level is ever between: tank by tank
        levels = [rng.uniform(0.02, 0.18) for _ in range(4)]
        for _ in range(200):
            for i in range(4):
                r = rng.random()
                levels[i] = rng.choice(marks) if r < 0.03 else min(max(levels[i] + rng.gauss(0, 0.004), -0.01), 0.21)
                if levels[i] != levels[i] and rng.random() < 0.7:
                    levels[i] = rng.uniform(0.02, 0.18)
            measured = rng.choice([MEASURED, BLIND]) if run % 3 == 0 else MEASURED
            quick.judge(list(levels), measured, quick_register.active)
            full.judge(list(levels), measured, full_register.active)
            assert quick_register.active == full_register.active
            assert (quick.tripped, quick.blind) == (full.tripped, full.blind)
            if rng.random() < 0.05 and quick.tripped:  # an operator resets every trip, where it may
                for trips in (quick, full):
                    try:
                        trips.reset(None, levels)
                    except ValueError:
                        pass
        assert quick_events == full_events
