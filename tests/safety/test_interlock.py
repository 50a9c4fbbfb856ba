"""Blind and stuck interlocks hand the plant back (issue 19).

The rules are docs/safety.md's ("What the safety layer does"): a tank cut off because it could not be
seen gets its pumps back on its own once its channel reads again, the reading has passed the
plausibility checks 3 cycles in a row after its first reading back, and the measured level is below
the trip level minus `trip_deadband_m`; a high-high trip on a measured level stays latched until
`qtsd ctl reset`. The return is bumpless: the tank's estimate restarts from the measurement and the
disturbance estimate is kept. The runs go through `qtsd sim` with a log, and the truth is the
simulated plant's; a replay of each log must give back every command.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from qtsd.cli.main import main
from qtsd.config import Config
from qtsd.recording.reader import read_run
from qtsd.safety.layer import SafetyLayer
from qtsd.tools.replay import replay

CONFIG = Config()
PERIOD_S = CONFIG.controller.period_s
TRIP_M = CONFIG.safety.trip_level_m
RELEASE_BELOW_M = TRIP_M[1] - CONFIG.safety.trip_deadband_m  # T2: 0.185 m
CHECKS = 3  # docs/safety.md: 3 checks in a row after the first reading back
NAN = math.nan
TABLE2 = """\
duration_s = {duration}
seed = 1
[plant]
gamma_a = 0.40
gamma_b = 0.35
initial_levels_m = [0.06, 0.05, 0.05, 0.04]
sensor_noise_std_m = 0.0005
[[setpoint]]
at_s = 0.0
h2_m = 0.0935
h4_m = 0.0675
"""


def _event(kind, at_s, channel, duration_s):
    return f'[[event]]\nkind = "{kind}"\nat_s = {at_s}\nchannel = {channel}\nduration_s = {duration_s}\n'


def _sim(tmp_path, name, events, duration=1800.0):
    scenario = tmp_path / f"{name}.toml"
    scenario.write_text(TABLE2.format(duration=duration) + "".join(events))
    log = tmp_path / f"{name}.mcap"
    assert main(["sim", str(scenario), "--log", str(log)]) == 0
    return read_run(log)


def _at(run, t_s):
    return next(c for c in run.cycles if c["t_s"] == t_s)


def _fed(cycle, i):
    return math.isfinite(cycle["estimator_levels_m"][i])


LOST_S = 240.0  # h2's loop open from 600 s: longer than T2's blind-time budget (about 150 s here)
BACK_S = 600.0 + LOST_S


@pytest.fixture(scope="module")
def h2_lost(tmp_path_factory):
    return _sim(tmp_path_factory.mktemp("lost"), "h2-lost", [_event("sensor_open", 600.0, 2, LOST_S)], duration=2100.0)


def test_a_lost_transmitter_is_trusted_again_after_three_plausible_readings_and_its_interlock_releases(h2_lost):
    run = h2_lost
    blind = [c for c in run.cycles if 600.0 <= c["t_s"] < BACK_S]
    assert any(c["trips"] == ["trip_blind:T2"] and c["pump_flow_m3s"] == [0.0, 0.0] for c in blind)
    # It reads from BACK_S on; the first reading anchors the checks, three more pass them.
    first_back, trusted = BACK_S, BACK_S + CHECKS * PERIOD_S
    for t in np.arange(first_back, trusted, PERIOD_S):
        c = _at(run, t)
        assert math.isfinite(c["levels_m"][1]) and not _fed(c, 1) and c["trips"] == ["trip_blind:T2"], t
    c = _at(run, trusted)
    assert _fed(c, 1) and c["estimator_levels_m"][1] < RELEASE_BELOW_M
    assert c["trips"] == [] and min(c["pump_flow_m3s"]) > 0  # given back in the same cycle, nobody reset it
    assert c["estimator_restarted"] == "h2"
    kinds = [(e["kind"], e["t_s"]) for e in run.events]
    assert ("sensor_trusted", trusted) in kinds and ("trip_released", trusted) in kinds
    assert not any(e["kind"] in ("trip_reset", "command") for e in run.events)


def test_the_return_is_bumpless_the_estimate_restarts_from_the_measurement_and_d_is_kept(h2_lost):
    run = h2_lost
    trusted = BACK_S + CHECKS * PERIOD_S
    before, back = _at(run, trusted - PERIOD_S), _at(run, trusted)
    # The tank's estimate starts at its measurement (its innovation is zero) ...
    assert abs(back["estimate_m"][1] - back["estimator_levels_m"][1]) < 0.5e-3
    # ... and the disturbance estimate of T2 is kept: nothing reset the estimator (that zeroes d).
    assert not any(c["controller_reset"] for c in run.cycles)
    assert back["disturbance_m"][1] == pytest.approx(before["disturbance_m"][1], rel=0.05)
    assert abs(back["disturbance_m"][1]) > 1e-4


def test_a_replay_gives_back_every_command_and_needs_the_recorded_restart(h2_lost):
    report = replay(h2_lost)
    assert report.reproduced and report.compared == len(h2_lost.cycles)
    # The record's estimator_restarted carries the decision: without it the replay differs from there on
    # (once the pumps come off their limit: right after the return they are at full flow either way).
    stripped = [(topic, {k: v for k, v in m.items() if k != "estimator_restarted"}) for topic, m in
                h2_lost.messages]
    report = replay(dataclasses.replace(h2_lost, messages=stripped))
    assert not report.reproduced and report.first_difference_s >= BACK_S + CHECKS * PERIOD_S


def test_a_reading_that_drops_out_again_restarts_the_count(tmp_path):
    # A loose contact: the loop opens, makes for two cycles, opens for one more.
    run = _sim(tmp_path, "bounce", [_event("sensor_open", 600.0, 2, LOST_S),
                                    _event("sensor_open", BACK_S + 2 * PERIOD_S, 2, PERIOD_S)], duration=2100.0)
    assert not math.isfinite(_at(run, BACK_S + 2 * PERIOD_S)["levels_m"][1])
    again = BACK_S + 3 * PERIOD_S  # reads again: an anchor and three checks from here
    for t in np.arange(BACK_S, again + CHECKS * PERIOD_S, PERIOD_S):
        assert not _fed(_at(run, t), 1) and _at(run, t)["trips"] == ["trip_blind:T2"], t
    assert _fed(_at(run, again + CHECKS * PERIOD_S), 1) and _at(run, again + CHECKS * PERIOD_S)["trips"] == []


def test_a_stuck_transmitter_is_trusted_again_once_its_reading_moves_and_agrees_with_eq1(tmp_path):
    run = _sim(tmp_path, "stuck", [_event("sensor_stuck", 600.0, 2, 300.0)], duration=2100.0)
    frozen = [c for c in run.cycles if 600.0 <= c["t_s"] < 900.0]
    assert any("sensor_stuck:h2" in c["alarms"] for c in frozen)
    assert any(c["trips"] == ["trip_blind:T2"] for c in frozen)
    moved = 900.0  # the transmitter follows the tank again: its reading changes
    assert _at(run, moved)["raw_v"][1] != _at(run, moved - PERIOD_S)["raw_v"][1]
    assert "sensor_stuck:h2" not in _at(run, moved)["alarms"]
    for t in np.arange(moved, moved + CHECKS * PERIOD_S, PERIOD_S):
        assert not _fed(_at(run, t), 1), t
    c = _at(run, moved + CHECKS * PERIOD_S)
    assert _fed(c, 1) and c["trips"] == [] and c["estimator_restarted"] == "h2"
    assert replay(run).reproduced
    end = [c for c in run.cycles if c["t_s"] >= 2000.0]
    assert all(c["trips"] == [] for c in end)
    h2, h4 = (np.mean([p["levels_m"][i] for p in run.plant if p["t_s"] >= 2000.0]) for i in (1, 3))
    assert abs(h2 - 0.0935) < 0.5e-3 and abs(h4 - 0.0675) < 0.5e-3


def test_a_transmitter_that_moves_once_and_freezes_again_is_not_trusted(tmp_path):
    # It moves at 900 s and holds that output again from 904 s for 200 s: an unchanged reading never
    # passes a check of a transmitter that was stuck, so it stays blind until it truly moves.
    run = _sim(tmp_path, "stuck-twice", [_event("sensor_stuck", 600.0, 2, 300.0),
                                         _event("sensor_stuck", 904.0, 2, 200.0)], duration=2400.0)
    assert all(not _fed(c, 1) for c in run.cycles if 900.0 <= c["t_s"] < 1104.0 + CHECKS * PERIOD_S)
    assert _fed(_at(run, 1104.0 + CHECKS * PERIOD_S), 1)
    assert all(c["trips"] == [] for c in run.cycles if c["t_s"] >= 1104.0 + CHECKS * PERIOD_S)


# -- the release rule on the layer alone -----------------------------------------------------------------

LEVELS = [0.12, 0.10, 0.09, 0.07]
FLOWS = (1e-5, 6e-6)


def _tripped_blind_t2():
    """A layer whose T2 has been blind until its budget ran out (trip_blind:T2)."""
    s = SafetyLayer(CONFIG)
    for k in range(40):
        fed = [NAN if (k > 0 and i == 1) else h for i, h in enumerate(LEVELS)]
        s.track_blind(PERIOD_S * k, fed, FLOWS)
        d = s.decide("auto", FLOWS, LEVELS, False)
        if d.trips:
            assert d.trips == ["trip_blind:T2"]
            return s, PERIOD_S * k
    raise AssertionError("T2's budget never ran out")


def _measured(s, t_s, h2_m):
    levels = [LEVELS[0], h2_m, LEVELS[2], LEVELS[3]]
    s.track_blind(t_s, levels, FLOWS)
    return s.decide("auto", FLOWS, levels, False)


def test_a_blind_trip_releases_on_a_measured_level_below_the_trip_level_minus_the_deadband():
    s, t = _tripped_blind_t2()
    held = _measured(s, t + PERIOD_S, RELEASE_BELOW_M + 0.002)  # 0.187 m: measured, but not low enough
    assert held.trips == ["trip_blind:T2"] and held.flows_m3s == (0.0, 0.0)
    back = _measured(s, t + 2 * PERIOD_S, RELEASE_BELOW_M - 0.002)
    assert back.trips == [] and back.flows_m3s == FLOWS
    assert any(kind == "trip_released" for kind, _ in back.events)


def test_a_blind_tank_measured_at_its_trip_level_latches_as_high_high_until_reset():
    s, t = _tripped_blind_t2()
    high = _measured(s, t + PERIOD_S, TRIP_M[1] + 0.001)
    assert high.trips == ["high_high:T2"]
    later = _measured(s, t + 2 * PERIOD_S, 0.10)  # back down: a measured hazard still waits for the operator
    assert later.trips == ["high_high:T2"] and later.flows_m3s == (0.0, 0.0)
    assert s.reset_trip("T2") == "trip on T2 reset"


def test_an_estimate_at_the_trip_level_of_a_blind_tank_is_an_interlock_not_a_latch():
    s = SafetyLayer(CONFIG)
    s.track_blind(0.0, LEVELS, (0.0, 0.0))
    s.decide("auto", (0.0, 0.0), LEVELS, False)
    s.track_blind(PERIOD_S, [LEVELS[0], NAN, LEVELS[2], LEVELS[3]], (0.0, 0.0))
    d = s.decide("auto", FLOWS, [LEVELS[0], TRIP_M[1] + 0.001, LEVELS[2], LEVELS[3]], False)  # h2: the estimate
    assert d.trips == ["trip_blind:T2"]
    assert _measured(s, 2 * PERIOD_S, 0.10).trips == []


def test_under_the_lqr_the_interlock_releases_once_and_stays_released(tmp_path):
    # The LQR has no estimator: for a lost level it stands in the target. While h2 is checked on its way
    # back, T1's physics check (T1 drains into T2) must use h2's reading, not that stand-in, or h1's
    # readings look like jumps and T1 and T2 trip blind by turns, every cycle.
    scenario = tmp_path / "lqr.toml"
    scenario.write_text(TABLE2.format(duration=2100.0) + _event("sensor_open", 600.0, 2, LOST_S))
    log = tmp_path / "lqr.mcap"
    assert main(["sim", str(scenario), "--log", str(log), "--controller", "lqr"]) == 0
    run = read_run(log)
    trips = [e for e in run.events if e["kind"] == "trip"]
    released = [e for e in run.events if e["kind"] == "trip_released"]
    assert len(trips) == len(released) == 1 and trips[0]["detail"].startswith("trip_blind:T2")
    assert not [e for e in run.events if e["kind"] == "alarm" and e["detail"].startswith("sensor_implausible:h1")
                and e["t_s"] > BACK_S]  # from its first reading back on
    assert all(c["trips"] == [] and min(c["pump_flow_m3s"]) > 0 for c in run.cycles
               if BACK_S + 20.0 <= c["t_s"] < BACK_S + 140.0)
