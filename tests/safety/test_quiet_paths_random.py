"""The safety layer's fast paths against its general ones, on random and edge cycles (issue 21, review-29).

Three fast paths decide most cycles of the layer: the sensor screen's quiet cycle
(qtsd.safety.channel.screen_quiet, taken by SensorScreen.screen), the trips' early return (Trips.judge) and
the blind bounds' written-out anchors (BlindLevels._all_measured). Each must decide exactly what the general
path decides. Two layers are fed the same cycles, in the order a cycle calls them (screen, track_blind,
settle, decide: qtsd.runtime.cycle); one has every fast path forced off by the simplest means (the quiet
test always False, no level ever between its alarms, every anchor through _carry_anchors). After every
cycle both must have screened the same levels, decided the same flows, mode and trips, and hold the same
alarms (with their ISA-18.2 states), events, blind bounds and per-channel state.

The cycles are what the layer's rules are about at their edges (docs/safety.md; NAMUR NE43's 3.6, 3.8, 20.5
and 21 mA; the configuration's alarm, clear and trip levels): readings exactly at an alarm or trip level,
at NE43's limits and one step past them, NaN and inf, a reading that repeats (a stuck transmitter while
the pumps move the tank), a one-cycle spike and a step that stays (the jump check), a channel that fails and
comes back (the return checks), a late cycle, a failed read of the DAQ, a restart, unknown flows, and an operator who acknowledges alarms and
resets trips between cycles.
"""

from __future__ import annotations

import math
import random

import pytest

from qtsd.config import Config, parse_config
from qtsd.mode import Mode
from qtsd.plant.physics import level_derivatives, steady_state_levels
from qtsd.plant.signals import convert_channels
from qtsd.safety import sensors
from qtsd.safety.layer import SafetyLayer
from qtsd.safety.trips import Trips
from helpers.blind_reference import all_measured_by_carry

CONFIGS = {
    "shipped": Config(),
    # each channel its own calibration, each tank its own alarm and trip levels
    "per-tank": parse_config({"sensors": {"level_at_4ma_m": [0.0, 0.01, -0.002, 0.005],
                                          "level_at_20ma_m": [0.25, 0.24, 0.3, 0.251]},
                              "safety": {"high_alarm_m": [0.18, 0.19, 0.17, 0.185], "low_alarm_m": [0.02, 0.015, 0.03, 0.01],
                                         "trip_level_m": [0.192, 0.195, 0.191, 0.1905]}}),
}
CONFIG = CONFIGS["shipped"]
# loop currents at NAMUR NE43's limits and one step past them, and a failed wire
MARKS_A = [3.6e-3, 3.8e-3, 20.5e-3, 21e-3, 3.8e-3 - 1e-9, 20.5e-3 + 1e-9, 3.6e-3 - 1e-9, 21e-3 + 1e-9, 2e-3, 0.0]
TANKS = CONFIG.model.tanks()
TABLE_II_M3S = (8.33e-6, 7.5e-6)  # the paper's Table II operating point's pump flows
ADC_V = 5.0 / 65536  # the raw readings quantised, so that quiet readings repeat as a real ADC's do


def _general(layer: SafetyLayer) -> SafetyLayer:
    """The layer with every fast path off: each cycle through the general path."""
    layer._sensors._quiet = lambda reading: False
    layer._trips._quiet_m = ((math.inf, -math.inf),) * 4
    blind = layer.blind

    blind._all_measured = lambda *args: all_measured_by_carry(blind, *args)  # BlindLevels._all_measured before 3c484a4
    return layer


def _state(layer: SafetyLayer) -> str:
    s, b = layer._sensors, layer.blind
    channels = [(c.stuck.last_raw_v, c.stuck.repeats, c.stuck.stuck, list(c.stuck.history), c.stuck._ramp_m,
                 c.stuck._frozen_ref, c.stuck._predicted_cycles, None if c.stuck._path is None else list(c.stuck._path),
                 c.jump.trend_m, c.jump.mismatch, c.jump.jump_ref_m, c.jump._held,
                 c.back.lost, c.back.ref_m, c.back._checks, c.back._t_s, c.back._step_m, c.back._was_stuck)
                for c in s.channels]
    alarms = {k: (a.state, a.detail, a.raised_t_s, a.cleared_t_s) for k, a in layer.register.alarms.items()}
    return repr((channels, s.best_m, s.best_t_s, s.restarted, s.run_start, s.stuck_now, s.flows_m3s,
                 dict(layer.register.active), alarms, sorted(layer._trips.tripped), sorted(layer._trips.blind),
                 b._anchor, b._run_anchor, b.since_s, b.bound_m, b._known_m, b._from_upper_m3s,
                 layer.last_levels_m, layer.measured_m))


def _marks_m(config) -> list[list[float]]:
    """Per tank, the levels its rules turn on (alarm, clear, trip, release), each exactly and a hair either side."""
    s = config.safety
    return [sorted({x + d for x in (s.high_alarm_m[i], s.high_alarm_m[i] - s.alarm_deadband_m, s.low_alarm_m[i],
                                    s.low_alarm_m[i] + s.alarm_deadband_m, s.trip_level_m[i],
                                    s.trip_level_m[i] - s.trip_deadband_m)
                    for d in (0.0, 1e-12, -1e-12)}) for i in range(4)]


# one seed a configuration in the fast lane; three more in the slow lane (a fuzz of thousands of cycles)
@pytest.mark.parametrize("seed", [0, *(pytest.param(seed, marks=pytest.mark.slow) for seed in (1, 2, 3))])
@pytest.mark.parametrize("name", sorted(CONFIGS))
def test_the_layers_fast_paths_decide_every_random_and_edge_cycle_as_its_general_paths(name, seed, monkeypatch):
    config = CONFIGS[name]
    sensors_cfg, marks_m = config.sensors, _marks_m(config)
    r_ohm, lo_m, hi_m = sensors_cfg.shunt_resistance_ohm, sensors_cfg.level_at_4ma_m, sensors_cfg.level_at_20ma_m

    def _volts(level_m: float, i: int) -> float:
        current = 4e-3 + (level_m - lo_m[i]) / (hi_m[i] - lo_m[i]) * 16e-3
        return round(current * r_ohm / ADC_V) * ADC_V

    rng = random.Random(seed)
    fast, full = SafetyLayer(config), _general(SafetyLayer(config))
    taken = {"quiet": 0, "judged": 0, "at_mark": 0}
    quiet, judge = sensors.screen_quiet, Trips.judge

    def counted_quiet(*args):
        taken["quiet"] += 1
        return quiet(*args)

    def counted_judge(self, levels_m, is_measured, alarms):
        if self is fast._trips and not alarms and not self.blind:
            between = all(lo < h < hi for (lo, hi), h in zip(self._quiet_m, levels_m))
            taken["judged"] += between  # the early return's cycle
            taken["at_mark"] += not between and all(lo <= h <= hi for (lo, hi), h in zip(self._quiet_m, levels_m))
        return judge(self, levels_m, is_measured, alarms)

    monkeypatch.setattr(sensors, "screen_quiet", counted_quiet)
    monkeypatch.setattr(Trips, "judge", counted_judge)
    levels = list(steady_state_levels(TABLE_II_M3S, TANKS))
    raw = [_volts(h, i) for i, h in enumerate(levels)]
    pumped = TABLE_II_M3S
    frozen = [0] * 4  # cycles a channel's raw reading stays as it is (a stuck transmitter)
    t = 0.0
    for k in range(700):
        calm = (k // 60) % 2 == 0  # stretches of quiet cycles, in turn with stretches of faults
        dt = 4.0 if rng.random() > 0.01 or calm else rng.choice([6.0, 10.0, 0.0])  # now and then late, or no time
        t += dt
        # the tanks follow eq. (1) at the flows the pumps had; the flows are those of Table II's point with a
        # little movement in a calm stretch, anything in a stretch of faults, and now and then unknown
        rates = level_derivatives(levels, pumped, TANKS)
        levels = [min(max(h + r * dt + rng.gauss(0, 1e-4), 0.0), 0.21) for h, r in zip(levels, rates)]
        pumped = ((pumped[0] + rng.gauss(0, 2e-8), pumped[1] + rng.gauss(0, 2e-8)) if calm else
                  (rng.uniform(0, 1.385e-5), rng.uniform(0, 1.385e-5)))
        flows = pumped if calm or rng.random() > 0.02 else rng.choice([None, (math.nan, 5e-6), (math.inf, 0.0)])
        for i in range(4):
            r = rng.random() + 0.1 * calm
            if frozen[i]:
                frozen[i] -= 1  # raw[i] repeats
            elif r < 0.01:
                frozen[i] = rng.randrange(2, 25)
            elif r < 0.03:
                raw[i] = rng.choice(MARKS_A) * r_ohm  # NE43's limits, past them, a failed wire
            elif r < 0.04:
                raw[i] = rng.choice([math.nan, math.inf, -math.inf])
            elif r < 0.07:
                levels[i] = rng.choice(marks_m[i])
                raw[i] = _volts(levels[i], i)
            elif r < 0.09:
                raw[i] = _volts(levels[i] + rng.choice([-0.03, 0.03, 0.012]), i)  # a spike, or a step if it stays
            elif r < 0.12:
                pass  # the same raw reading as the last cycle's
            else:
                raw[i] = _volts(levels[i] + rng.gauss(0, 3e-4), i)  # a noisy transmitter
        reading = convert_channels(raw, sensors_cfg)
        estimate = [h + rng.gauss(0, 0.002) for h in levels]  # the controller's estimate, near the tanks
        if rng.random() < 0.01 and not calm:
            estimate[rng.randrange(4)] = math.nan
        requested = (rng.uniform(0, 1.5e-5), rng.uniform(0, 1.5e-5))
        # now and then a level judged exactly at (or a hair from) an alarm, clear or trip level, in a quiet cycle
        # too (a real one that reached it: the screened levels come from quantised volts and rarely hit one)
        j = rng.randrange(4)
        edge_m = (config.safety.high_alarm_m[j], config.safety.low_alarm_m[j])  # the early return's own edges
        at_mark = (j, rng.choice(edge_m if rng.random() < 0.5 else marks_m[j])) if rng.random() < 0.05 else None
        answers = []
        if not calm and rng.random() < 0.015:  # the DAQ's read failed (qtsd.runtime.cycle.read's failure path)
            for layer in (fast, full):
                layer.forget_levels()
                layer.track_blind(t, [math.nan] * 4, (config.limits.flow_max_m3s,) * 2, fresh=False)
                decision = layer.decide(Mode.AUTO, (0.0, 0.0), [math.nan] * 4, False, "read failed: injected")
                answers.append(repr((decision, layer.take_events(), layer.trip_names(), _state(layer))))
            assert answers[0] == answers[1], f"seed {seed}, cycle {k} (a failed read): the fast paths decided otherwise"
            continue
        for layer in (fast, full):
            screened = layer.screen(t, list(raw), reading, flows, ADC_V)
            # what the pumps delivered at most (the latch's: the limit where the flows are unknown)
            layer.track_blind(t, screened, flows if flows is not None and all(map(math.isfinite, flows))
                              else (config.limits.flow_max_m3s,) * 2)
            reset = layer.settle(t, screened, list(estimate))
            judged_m = list(layer.last_levels_m)
            if at_mark is not None:
                judged_m[at_mark[0]] = at_mark[1]
            decision = layer.decide(Mode.AUTO, requested, judged_m, False)
            answers.append(repr((screened, reset, decision, layer.take_events(), layer.trip_names(), _state(layer))))
        assert answers[0] == answers[1], f"seed {seed}, cycle {k}: the fast paths decided otherwise"
        if rng.random() < 0.004:  # the daemon restarts: a fresh layer (nothing latched, no levels yet)
            fast, full = SafetyLayer(config), _general(SafetyLayer(config))
        elif rng.random() < 0.05:  # the operator, between cycles: acknowledge, reset what may be reset
            for layer in (fast, full):
                layer.acknowledge(None)
                try:
                    layer.reset_trip(None, layer.last_levels_m)
                except ValueError:
                    pass
            assert _state(fast) == _state(full)
    # both fast paths were taken, and often; and a quiet cycle's level at an alarm's edge went the general way
    assert taken["quiet"] > 100 and taken["judged"] > 100 and taken["at_mark"] >= 1, taken
