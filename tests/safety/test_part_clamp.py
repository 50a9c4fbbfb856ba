"""qtsd.safety.clamp alone: every command within the flow limits, 0 (pump off) allowed, NaN to the safe flow.

The rule is the configuration's ([limits] flow_min_m3s .. flow_max_m3s: the range in which the pump's
curve was identified, docs/configuration.md); qtsd.config refuses safe flows outside it (other than 0).
"""

from __future__ import annotations

import math

from qtsd.safety.clamp import OutputClamp

LO, HI = 4.15e-6, 13.85e-6  # the default [limits]
CLAMP = OutputClamp(LO, HI, (0.0, 5e-6))


def test_commands_beyond_the_limits_get_the_limit_and_within_them_pass_unchanged():
    assert CLAMP.clamped([20e-6, 1e-6]) == [HI, LO]
    assert CLAMP.clamped([8e-6, 9.5e-6]) == [8e-6, 9.5e-6]
    assert CLAMP.clamped([-1e-6, HI]) == [LO, HI]  # a negative flow is no pump off


def test_zero_is_a_pump_off_and_stays_zero():
    assert CLAMP.clamped([0.0, 0.0]) == [0.0, 0.0]
    assert CLAMP.clamp(0.0, 1) == 0.0


def test_a_command_that_is_not_a_number_gets_that_pumps_safe_flow():
    assert CLAMP.clamped([math.nan, math.inf]) == [0.0, 5e-6]
    assert CLAMP.clamped([-math.inf, math.nan]) == [0.0, 5e-6]


def test_clamped_and_clamp_agree_on_every_kind_of_command():
    for q in (math.nan, math.inf, -math.inf, -1.0, 0.0, 1e-9, LO, 8e-6, HI, 1.0):
        assert CLAMP.clamped([q, q]) == [CLAMP.clamp(q, 0), CLAMP.clamp(q, 1)], q


def test_the_safe_state_is_each_pumps_safe_flow():
    assert CLAMP.safe() == [0.0, 5e-6]
