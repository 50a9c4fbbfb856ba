"""The online estimator with outlets (qtsd/control/adaptation.py, SplitEstimator(..., outlets=True), what
model.adaptation runs) against a plant simulated by eq. (1).

The truth is the simulated plant: the second mismatch of config/scenarios/second-mismatch.toml (gammas
0.33/0.42, outlets a2 6.6 and a4 6.1 mm^2; the wall holes Table I's). The estimator is given the
model's areas (Table I: a2 6.0, a4 6.7 mm^2, gamma 0.25/0.25) and never the truth. Levels carry
Table II's 0.5 mm of noise; flows are the pumps' own, as the cycle logs them. Leaks are holes to the
reservoir (the simulator's, ERRATA.md's plant with an extra outlet).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from qtsd.config import Config
from qtsd.control.adaptation import (MAX_OUTLET_HALF_WIDTH, OUTLET_BOUNDS_M2, SplitEstimate, SplitEstimator,
                                     advise)
from qtsd.plant.physics import integrate, steady_state_levels

PERIOD_S = 4.0
NOISE_M = 0.0005
MODEL = Config().model.tanks()  # gamma 0.25/0.25, a1..a4 8.5, 6.0, 8.5, 6.7 mm^2
PLANT = MODEL.with_changes(gamma_a=0.33, gamma_b=0.42, outlet_areas_m2=(8.5e-6, 6.6e-6, 8.5e-6, 6.1e-6))
LEAK_M2 = 3e-6  # half of a2: a hole no model knows of


def _steps(seed: int, hold_s: float = 40.0):
    """Each pump stepped at random between 6 and 11 ml/s every hold_s, independently: an informative run."""
    table = np.random.default_rng(100 + seed).uniform(6e-6, 11e-6, size=(200, 2))
    return lambda t: tuple(table[int(t // hold_s)])


def _fits(flows, seed=0, plant=PLANT, leak_areas_m2=(0.0,) * 4, duration_s=1200.0):
    """Every fit of the estimator over a simulated run; ``flows(t)`` the pumps' flows for the period from t."""
    est = SplitEstimator(MODEL, PERIOD_S, outlets=True)
    rng = np.random.default_rng(seed)
    h = steady_state_levels(np.array(flows(0.0)), plant)
    fits, q_before = [], None
    for k in range(int(duration_s / PERIOD_S)):
        t = k * PERIOD_S
        fit = est.add(t, h + rng.normal(0.0, NOISE_M, 4), q_before)
        if fit is not None:
            fits.append(fit)
        q = flows(t)
        h = np.array(integrate(h, q, plant, PERIOD_S, leak_areas_m2))
        q_before = q
    return est, fits


def _held(fit: SplitEstimate, gamma_a, gamma_b, a2, a4) -> list[bool]:
    """Which of the four 95 % intervals hold the given values."""
    (e2, e4), (w2, w4) = fit.outlet_areas_m2, fit.outlet_half_widths_m2
    return [abs(fit.gamma_a - gamma_a) <= fit.half_width_a, abs(fit.gamma_b - gamma_b) <= fit.half_width_b,
            abs(e2 - a2) <= w2, abs(e4 - a4) <= w4]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_split_and_the_outlets_converge_inside_their_intervals_and_apart_from_the_model(seed):
    _, fits = _fits(_steps(seed), seed=seed)
    confident = [f for f in fits if f.confident]  # a window whose outflows moved little is wide, not wrong
    assert len(confident) >= 10
    last = confident[-1]
    assert all(_held(last, 0.33, 0.42, 6.6e-6, 6.1e-6)), last
    assert all(w <= MAX_OUTLET_HALF_WIDTH * a for a, w in zip(last.outlet_areas_m2, last.outlet_half_widths_m2))
    # the intervals tell the plant from the configured model, outlets included
    assert not last.covers(MODEL.gamma_a, MODEL.gamma_b, MODEL.outlet_areas_m2)


def test_each_interval_holds_the_truth_on_most_confident_fits():
    # six seeds of ~25 confident fits; a 95 % interval that held the truth on fewer than 85 % would be
    # overconfident (measured: 89-93 % each)
    held = np.array([_held(f, 0.33, 0.42, 6.6e-6, 6.1e-6)
                     for seed in range(6) for f in _fits(_steps(seed), seed=seed)[1] if f.confident])
    assert len(held) >= 100
    assert np.all(held.mean(axis=0) >= 0.85), held.mean(axis=0)


@pytest.mark.parametrize("tank", [1, 3])
def test_a_leak_from_t2_or_t4_is_learned_as_its_outlet_and_leaves_the_split_alone(tank):
    leak = [0.0] * 4
    leak[tank] = LEAK_M2  # from the start: the pair's outlet is wider by it
    _, fits = _fits(_steps(1), seed=1, leak_areas_m2=tuple(leak))
    last = fits[-1]
    a2, a4 = 6.6e-6 + (LEAK_M2 if tank == 1 else 0.0), 6.1e-6 + (LEAK_M2 if tank == 3 else 0.0)
    assert last.confident and all(_held(last, 0.33, 0.42, a2, a4)), last


@pytest.mark.parametrize("tank", [0, 2])
def test_a_leak_from_t1_or_t3_goes_to_the_pairs_outlet_and_moves_the_split_by_little(tank):
    # what the module docstring says: the pair's outlet takes it, the split moves by about 0.02
    leak = [0.0] * 4
    leak[tank] = LEAK_M2
    _, fits = _fits(_steps(1), seed=1, leak_areas_m2=tuple(leak))
    last = fits[-1]
    assert last.confident
    assert abs(last.gamma_a - 0.33) <= 0.03 and abs(last.gamma_b - 0.42) <= 0.03, last
    pair_outlet = last.outlet_areas_m2[0 if tank == 0 else 1]
    assert pair_outlet == pytest.approx((6.6e-6 if tank == 0 else 6.1e-6) + LEAK_M2, rel=0.1)


def test_constant_flows_are_not_informative():
    est, fits = _fits(lambda t: (8.33e-6, 7.5e-6))
    assert fits and all(not f.excited for f in fits)
    assert est.standing is None
    assert advise(0.25, 0.25, est.standing, MODEL.outlet_areas_m2).verdict == "none"


def test_advice_with_outlets_says_what_adoption_would_change_and_keeps_the_wall_holes():
    est, _ = _fits(_steps(2), seed=2)
    standing = est.standing
    advice = advise(MODEL.gamma_a, MODEL.gamma_b, standing, MODEL.outlet_areas_m2)
    assert advice.verdict == "adopt"
    assert "a2 6.000 mm^2" in advice.sentence and f"a2 {standing.outlet_areas_m2[0] * 1e6:.3f} mm^2" in advice.sentence
    changes = advice.tank_changes(MODEL)
    new = MODEL.with_changes(**changes)
    assert new.outlet_areas_m2 == (8.5e-6, standing.outlet_areas_m2[0], 8.5e-6, standing.outlet_areas_m2[1])
    assert (new.gamma_a, new.gamma_b) == (standing.gamma_a, standing.gamma_b)
    event = advice.adopted(MODEL)
    assert "a2 6.000 -> " in event and "a4 6.700 -> " in event and "95 % intervals" in event
    # a model that holds the split but not an outlet is still told: the outlets alone are reason to adopt
    split_right = advise(standing.gamma_a, standing.gamma_b, standing, MODEL.outlet_areas_m2)
    assert split_right.verdict == "adopt"
    # one inside every interval: nothing to change
    inside = (8.5e-6, standing.outlet_areas_m2[0], 8.5e-6, standing.outlet_areas_m2[1])
    assert advise(standing.gamma_a, standing.gamma_b, standing, inside).verdict == "hold"
    # without the model's outlets the advice is the split's alone (gamma_a, gamma_b)
    assert advise(MODEL.gamma_a, MODEL.gamma_b, standing).tank_changes(MODEL).keys() == {"gamma_a", "gamma_b"}


def test_an_outlet_outside_the_bounds_is_not_advised():
    beyond = SplitEstimate(0.0, 0.33, 0.42, 0.01, 0.01, (0.01, 0.01), 75,
                           (OUTLET_BOUNDS_M2[1] * 1.1, 6.1e-6), (1e-7, 1e-7), (0.01, 0.01))
    advice = advise(0.25, 0.25, beyond, MODEL.outlet_areas_m2)
    assert advice.verdict == "refuse_bounds" and math.isnan(advice.gamma_a) and advice.outlet_areas_m2 is None


def test_the_sign_rule_holds_with_outlets():
    est, _ = _fits(_steps(2), seed=2)
    assert advise(0.6, 0.6, est.standing, MODEL.outlet_areas_m2).verdict == "refuse_sign"
