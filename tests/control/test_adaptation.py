"""The online split estimator (qtsd/control/adaptation.py) against a plant simulated by eq. (1).

The truth is the simulated plant's gamma_a and gamma_b (Table II's 0.40/0.35, the paper's Section IV,
config/scenarios/paper-table2.toml); the estimator is given the model's areas (Table I) and never the
truth. Levels carry Table II's 0.5 mm of noise; flows are the pumps' own, as the cycle logs them.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from qtsd.config import Config
from qtsd.control.adaptation import MAX_HALF_WIDTH, SplitEstimator, advise
from qtsd.plant.physics import integrate, steady_state_levels

PERIOD_S = 4.0
TRUE_GAMMA = (0.40, 0.35)
NOISE_M = 0.0005


def _truth(leak_areas_m2=(0.0,) * 4):
    return Config().model.tanks().with_changes(gamma_a=TRUE_GAMMA[0], gamma_b=TRUE_GAMMA[1]), leak_areas_m2


def _run(flows, seed=0, leak_from_s=None, leak_areas_m2=(0.0,) * 4, duration_s=1200.0):
    """The estimator's fits over a simulated run; ``flows(t)`` the pumps' flows for the period from t."""
    truth, _ = _truth()
    model = Config().model.tanks()  # what the controller is configured with: gamma 0.25/0.25
    est = SplitEstimator(model, PERIOD_S)
    rng = np.random.default_rng(seed)
    h = steady_state_levels(np.array(flows(0.0)), truth)
    fits, q_before = [], None
    for k in range(int(duration_s / PERIOD_S)):
        t = k * PERIOD_S
        measured = h + rng.normal(0.0, NOISE_M, 4)
        fit = est.add(t, measured, q_before)
        if fit is not None:
            fits.append(fit)
        q = flows(t)
        leak = leak_areas_m2 if leak_from_s is not None and t >= leak_from_s else (0.0,) * 4
        h = np.array(integrate(h, q, truth, PERIOD_S, leak))
        q_before = q
    return est, fits


def _steps(seed=0, hold_s=40.0):
    """Each pump stepped at random between 6 and 11 ml/s every hold_s, independently: an informative run."""
    rng = np.random.default_rng(100 + seed)
    table = rng.uniform(6e-6, 11e-6, size=(200, 2))
    return lambda t: tuple(table[int(t // hold_s)])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_converges_to_the_true_split_inside_its_interval(seed):
    est, fits = _run(_steps(seed), seed=seed)
    last = fits[-1]
    assert last.excited and last.confident, last
    assert last.covers(*TRUE_GAMMA), last
    assert last.half_width_a <= MAX_HALF_WIDTH and last.half_width_b <= MAX_HALF_WIDTH
    # and the interval is not so wide that it holds the configured model too: it tells them apart
    assert not last.covers(0.25, 0.25)


def test_constant_flows_are_not_informative_and_do_not_move_the_estimate():
    est, fits = _run(lambda t: (8.33e-6, 7.5e-6))
    assert fits, "the window filled"
    assert all(not f.excited for f in fits)
    assert est.standing is None  # nothing stands: the model is not told anything
    assert advise(0.25, 0.25, est.standing).verdict == "none"


def test_an_estimate_stands_still_through_a_quiet_stretch():
    informative = _steps(0)
    est, fits = _run(lambda t: informative(t) if t < 800.0 else (8.33e-6, 7.5e-6), duration_s=1600.0)
    standing = est.standing
    assert standing is not None and standing.t_s < 800.0 + 300.0 + PERIOD_S  # the last informative window
    assert not fits[-1].excited
    assert standing.covers(*TRUE_GAMMA)


@pytest.mark.parametrize("tank", [0, 1, 2, 3])
def test_a_leak_does_not_bias_the_split_beyond_its_interval(tank):
    # a hole of 3 mm^2 to the reservoir, half of a2: a leak no model knows of, from the start
    leak = [0.0] * 4
    leak[tank] = 3e-6
    est, fits = _run(_steps(1), seed=1, leak_from_s=0.0, leak_areas_m2=tuple(leak))
    last = fits[-1]
    assert last.confident and last.covers(*TRUE_GAMMA), last


def test_advice_says_what_adoption_would_change_and_refuses_a_sign_change():
    est, fits = _run(_steps(2), seed=2)
    advice = advise(0.25, 0.25, est.standing)
    assert advice.verdict == "adopt"
    assert "0.250" in advice.sentence and f"{est.standing.gamma_a:.3f}" in advice.sentence
    assert math.isclose(advice.gamma_a, est.standing.gamma_a)
    # the same estimate on a model whose 1 - gamma_a - gamma_b has the other sign: never adopted
    assert advise(0.6, 0.6, est.standing).verdict == "refuse_sign"
    # and on a model inside the interval: nothing to change
    assert advise(est.standing.gamma_a, est.standing.gamma_b, est.standing).verdict == "hold"


def test_a_lost_level_restarts_the_window():
    truth, _ = _truth()
    est = SplitEstimator(truth, PERIOD_S)
    h = steady_state_levels(np.array((8e-6, 8e-6)), truth)
    for k in range(est.window - 1):
        est.add(k * PERIOD_S, h, (8e-6, 8e-6))
    est.add((est.window - 1) * PERIOD_S, [h[0], math.nan, h[2], h[3]], (8e-6, 8e-6))
    assert all(est.add((est.window + k) * PERIOD_S, h, (8e-6, 8e-6)) is None for k in range(est.window - 1))


def test_an_estimate_outside_the_bounds_is_not_advised():
    from qtsd.control.adaptation import GAMMA_BOUNDS, SplitEstimate

    beyond = SplitEstimate(0.0, GAMMA_BOUNDS[1] + 0.02, 0.2, 0.01, 0.01, (0.01, 0.01), 75)
    advice = advise(0.25, 0.25, beyond)
    assert advice.verdict == "refuse_bounds" and math.isnan(advice.gamma_a)
