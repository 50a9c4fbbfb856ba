"""The screening parts alone: qtsd.safety.stuck, qtsd.safety.plausible and qtsd.safety.channel.

Rules and where they come from:
- NAMUR NE43: a loop current below 3.6 mA or above 21 mA is a failed transmitter or wire; 3.6-3.8 and
  20.5-21 mA is beyond the measuring range (qtsd.plant.signals gives the status; the channel raises
  sensor_failed / sensor_out_of_range and feeds nothing to the estimator).
- NAMUR NE107: a frozen reading is a "failure" only when the process says it should have changed; a
  quiet tank at a steady state reads one value for hours on a fine ADC (docs/safety.md, "Stuck transmitters").
- A channel that comes back is trusted only after 3 plausible readings in a row after its first one
  back (docs/safety.md, "When a channel comes back": "After 3 such cycles in a row (12 s at the 4 s period)").
- Eq. (1) (ERRATA.md) run one period is the physics a reading is checked against, within
  level_jump_margin_m (5 mm by default): a one-cycle spike is rejected, a step that stays is accepted
  the cycle after, a reading that keeps drifting is real water (flow_mismatch).
"""

from __future__ import annotations

import math

from qtsd.config import Config
from qtsd.plant.physics import level_derivatives, steady_state_levels
from qtsd.plant.signals import FAILED, OK, OUT_OF_RANGE
from qtsd.safety.alarms import AlarmRegister
from qtsd.safety.channel import ChannelScreen
from qtsd.safety.plausible import RETURN_CHECK_CYCLES, JumpCheck, ReturnCheck
from qtsd.safety.stuck import StuckCheck

CONFIG = Config()
TANKS = CONFIG.model.tanks()
MARGIN = CONFIG.safety.level_jump_margin_m
N_STUCK = CONFIG.safety.stuck_cycles
FLOWS = (8.33e-6, 7.5e-6)
STEADY = list(steady_state_levels(FLOWS, TANKS))
STEP_M = [1e-5] * 4  # one input step: 0.01 mm


def test_a_quiet_tank_at_its_steady_state_that_reads_one_value_for_an_hour_is_not_stuck():
    check = StuckCheck(0, N_STUCK, TANKS)
    raw = 2.0
    for k in range(900):  # an hour at 4 s, the flows of the steady state, the tank where eq. (1) has it
        check.read(raw, k > 0, STEADY[0], False, STEADY, FLOWS, 4.0, STEP_M)
        assert not check.stuck, k


def test_a_reading_that_freezes_while_eq1_says_the_tank_moves_is_stuck_within_stuck_cycles():
    """T1's reading freezes at its steady state; then pump A runs at its upper limit, which eq. (1) says
    fills T1 by millimetres a minute: an unchanged reading cannot be the level."""
    check = StuckCheck(0, N_STUCK, TANKS)
    levels = list(STEADY)
    check.read(2.0, False, levels[0], False, levels, FLOWS, 4.0, None)
    check.read(2.0, True, levels[0], False, levels, FLOWS, 4.0, STEP_M)  # frozen: eq. (1)'s rate then
    found = None
    for k in range(2, 3 * N_STUCK):
        check.read(2.0, True, levels[0], False, levels, (13.85e-6, 7.5e-6), 4.0, STEP_M)
        if check.stuck:
            found = k
            break
    assert found is not None and found <= N_STUCK
    check.read(2.01, False, levels[0] + 1e-3, False, levels, FLOWS, 4.0, STEP_M)
    assert not check.stuck  # a reading that changes is no longer stuck


def test_a_one_cycle_spike_is_held_back_and_a_step_that_stays_is_accepted_the_cycle_after():
    events: list = []
    register = AlarmRegister(events.append)
    jump = JumpCheck(1, MARGIN, register.set, events)
    h = 0.10
    assert not jump.held(h, h, h)
    assert jump.held(h + 0.02, h, h)  # 20 mm off the physics: held
    assert not jump.held(h, h, h)  # back: it was a glitch
    assert jump.held(h + 0.02, h, h)
    assert not jump.held(h + 0.02, h, h)  # the same offset again: a step, accepted
    assert events[-1][0] == "alarm" and "stepped +20.0 mm" in events[-1][1]
    assert "flow_mismatch:T2" not in register.active


def test_a_reading_that_keeps_drifting_from_eq1_is_real_water_and_raises_flow_mismatch():
    events: list = []
    register = AlarmRegister(events.append)
    jump = JumpCheck(0, MARGIN, register.set, events)
    h = 0.10
    assert not jump.held(h, h, h)
    assert jump.held(h - 0.01, h, h)  # T1 10 mm lower than eq. (1) says
    assert not jump.held(h - 0.02, h - 0.01, h - 0.01)  # and on: drifting, fed to the estimator
    assert "flow_mismatch:T1" in register.active
    assert "pump A" in register.active["flow_mismatch:T1"]
    assert not jump.held(h - 0.01, h - 0.01, h - 0.01)  # back on the physics: cleared
    assert "flow_mismatch:T1" not in register.active


def _returning(check: ReturnCheck, t_s: float, level: float, moved: bool = True) -> bool:
    refs = [check.ref_m if math.isfinite(check.ref_m) else level] + STEADY[1:]
    return check.trusted(t_s, level, moved, refs, FLOWS, 0.0)


def test_a_returning_channel_is_trusted_at_its_third_check_after_its_first_reading_back():
    events: list = []
    check = ReturnCheck(0, MARGIN, 6.0, TANKS, events)
    check.lose()
    h = STEADY[0]
    results = []
    for k in range(RETURN_CHECK_CYCLES + 1):
        rate = level_derivatives([h] + STEADY[1:], FLOWS, TANKS)[0]
        results.append(_returning(check, 4.0 * k, h))
        h += rate * 4.0
    assert results == [False] * RETURN_CHECK_CYCLES + [True]  # 12 s after it first reads
    assert not check.lost and events[-1][0] == "sensor_trusted"


def test_a_failed_check_restarts_the_count():
    check = ReturnCheck(0, MARGIN, 6.0, TANKS, [])
    check.lose()
    h = STEADY[0]
    assert not _returning(check, 0.0, h)
    assert not _returning(check, 4.0, h)
    assert not _returning(check, 8.0, h + 0.02)  # a contact that drops: 20 mm off eq. (1)
    assert not _returning(check, 12.0, h + 0.02)
    assert not _returning(check, 16.0, h + 0.02)
    assert _returning(check, 20.0, h + 0.02)  # three good checks after the bad one


def test_a_transmitter_that_was_stuck_must_move_before_it_is_trusted():
    check = ReturnCheck(0, MARGIN, 6.0, TANKS, [])
    check.lose(stuck=True)
    h = STEADY[0]
    assert not any(_returning(check, 4.0 * k, h, moved=False) for k in range(10))
    assert check.lost


def _channel():
    events: list = []
    register = AlarmRegister(events.append)
    channel = ChannelScreen(0, N_STUCK, MARGIN, 6.0, TANKS, register.set, events, register.active)
    return channel, register, events


def _ctx(t_s, predicted=None):
    return (t_s, STEADY, FLOWS, 4.0, None, predicted, None)


def test_ne43_failed_and_out_of_range_currents_are_no_measurement_and_raise_their_alarm():
    channel, register, _ = _channel()
    level, _ = channel.screen(0.0, 0.5, False, FAILED, math.nan, 2.0e-3, _ctx(0.0))
    assert math.isnan(level) and "sensor_failed:h1" in register.active
    assert "2.00 mA" in register.active["sensor_failed:h1"]
    level, _ = channel.screen(4.0, 0.83, False, OUT_OF_RANGE, 0.0, 3.7e-3, _ctx(4.0))
    assert math.isnan(level) and "sensor_out_of_range:h1" in register.active
    assert "sensor_failed:h1" not in register.active


def test_a_channel_back_from_a_failure_feeds_nothing_until_its_checks_pass():
    channel, register, _ = _channel()
    channel.screen(0.0, 0.5, False, FAILED, math.nan, 2.0e-3, _ctx(0.0))
    h, fed = STEADY[0], []
    for k in range(1, 6):
        t = 4.0 * k
        refs = [channel.back.ref_m if math.isfinite(channel.back.ref_m) else h] + STEADY[1:]
        level, trusted = channel.screen(t, 1.0 + k * 1e-3, False, OK, h, 10e-3, (t, STEADY, FLOWS, 4.0, None, None, refs))
        fed.append((math.isfinite(level), trusted))
        h += level_derivatives([h] + STEADY[1:], FLOWS, TANKS)[0] * 4.0
    assert fed[:RETURN_CHECK_CYCLES] == [(False, False)] * RETURN_CHECK_CYCLES
    assert fed[RETURN_CHECK_CYCLES] == (True, True)  # trusted again: its tank's estimate restarts from it
    assert fed[RETURN_CHECK_CYCLES + 1] == (True, False)


def test_a_reading_far_from_eq1_is_held_back_with_its_alarm():
    channel, register, _ = _channel()
    h = STEADY[0]
    level, _ = channel.screen(0.0, 1.0, False, OK, h, 10e-3, _ctx(0.0, predicted=STEADY))
    assert level == h and not register.active
    level, _ = channel.screen(4.0, 1.1, False, OK, h + 0.03, 10e-3, _ctx(4.0, predicted=STEADY))
    assert math.isnan(level) and "sensor_implausible:h1" in register.active
