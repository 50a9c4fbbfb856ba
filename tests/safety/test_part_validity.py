"""qtsd.safety.validity alone: the gain check in the loop, latched, auto only, cleared by manual mode.

The rules (docs/safety.md, "When the model's gain has the wrong sign"; ARCHITECTURE.md "Safety"): a contradiction of the model's gain sign is
a diagnostic that latches until the operator takes the pumps (manual mode, for the identification
experiment); its response is the mildest safe one, hold the flows of the last measured steady state
(qtsd.safety.hold). Manual mode's experiments shut outlets and take walls out, so the check does not
judge them. The plant is eq. (1) with gamma 0.6/0.6 (1 - gamma_a - gamma_b = -0.2; the model's +0.5).
"""

from __future__ import annotations

from qtsd.config import Config
from qtsd.plant.physics import integrate, steady_state_levels
from qtsd.safety.alarms import AlarmRegister
from qtsd.safety.gain import PERSIST_CYCLES
from qtsd.safety.validity import ALARM, ModelValidity

CONFIG = Config()
STEPS_M3S = [(8e-6, 8e-6), (11e-6, 6e-6), (6e-6, 10e-6), (12e-6, 11e-6), (7e-6, 5e-6), (10e-6, 9e-6)]


def _make():
    events: list = []
    register = AlarmRegister(events.append)
    lim = CONFIG.limits
    return ModelValidity(CONFIG.model.tanks(), 4.0, lim.level_min_m, lim.level_max_m, register.set,
                         register.active), register


def _drive(validity, cycles, auto=True):
    plant = CONFIG.model.tanks().with_changes(gamma_a=0.6, gamma_b=0.6)
    h = tuple(steady_state_levels(STEPS_M3S[0], plant))
    raised_at = None
    for k in range(cycles):
        q = STEPS_M3S[(k // 15) % len(STEPS_M3S)]
        validity.mode(auto, not auto)
        validity.add(4.0 * k, list(h), q if k else None, False)
        if raised_at is None and validity.mismatch is not None:
            raised_at = k
        h = integrate(h, q, plant, 4.0)
    return raised_at


def test_a_contradicted_gain_sign_latches_in_auto_and_the_pumps_hold_flows_within_the_limits():
    validity, register = _make()
    assert validity.hold() == (None, None)  # nothing latched: the controller's flows
    raised_at = _drive(validity, 150)
    assert raised_at is not None and raised_at >= validity.check.window + PERSIST_CYCLES - 2
    assert ALARM in register.active and "+0.50" in register.active[ALARM]
    why, held = validity.hold()
    lim = CONFIG.limits
    assert why is None and all(lim.flow_min_m3s <= q <= lim.flow_max_m3s for q in held)


def test_manual_mode_clears_the_latch_and_is_never_judged():
    validity, register = _make()
    _drive(validity, 150)
    assert validity.mismatch is not None
    validity.mode(False, True)
    assert validity.mismatch is None and ALARM not in register.active
    assert validity.hold() == (None, None)
    assert _drive(validity, 300, auto=False) is None  # the operator's experiments: no verdict


def test_a_broken_balance_restarts_the_window():
    """A tank that drifts from the physics (flow_mismatch) or a late cycle: no verdict from that window."""
    validity, _ = _make()
    plant = CONFIG.model.tanks().with_changes(gamma_a=0.6, gamma_b=0.6)
    h = tuple(steady_state_levels(STEPS_M3S[0], plant))
    for k in range(300):
        q = STEPS_M3S[(k // 15) % len(STEPS_M3S)]
        validity.mode(True, False)
        validity.add(4.0 * k, list(h), q if k else None, k % 50 == 0)  # broken every 50 cycles (< a window)
        h = integrate(h, q, plant, 4.0)
    assert validity.mismatch is None
