"""qtsd.safety.gain's parts alone, against references computed another way (numpy over the window).

The running sums (issue 21: the gain check as an O(1) update) must give what a rebuild of the window
would: the means and centred co-moments of the last ``window`` samples, and the least-squares fit
Z = z0 + alpha Q1 + beta Q2 + kappa S over them (numpy.linalg.lstsq here), whose (alpha - beta) / 2 is
1 - gamma_a - gamma_b. The plant is eq. (1) (qtsd.plant.physics.integrate) with a split the model does
not have (gamma 0.6/0.6: ERRATA.md, a split the rig can reach).
"""

from __future__ import annotations

import numpy as np

from qtsd.config import Config
from qtsd.plant.physics import integrate, steady_state_levels
from qtsd.safety.gain import GainSignCheck, PairBalances, WindowMoments

CONFIG = Config()
STEPS_M3S = [(8e-6, 8e-6), (11e-6, 6e-6), (6e-6, 10e-6), (12e-6, 11e-6), (7e-6, 5e-6), (10e-6, 9e-6)]


def test_the_window_sums_are_the_mean_and_co_moments_of_the_last_window_samples():
    rng = np.random.default_rng(3)
    window = 75
    moments = WindowMoments(window)
    samples = []
    for k in range(4 * window + 17):  # across three window edges and into a fourth window
        x = tuple(float(v) for v in rng.normal([1e-3, 2e-3, 1e-5, 5e-4], [1e-4, 3e-4, 1e-6, 2e-5]) + k * 1e-6)
        samples.append(x)
        moments.push(x)
        last = np.array(samples[-window:])
        centred = last - last.mean(axis=0)
        reference = centred.T @ centred
        assert np.allclose(moments.mean, last.mean(axis=0), rtol=1e-12, atol=0), k
        upper = np.triu_indices(4)
        assert np.allclose(np.array(moments.co)[upper], reference[upper], rtol=1e-8, atol=1e-20), k


def _fed(gamma, cycles):
    """The levels (noise-free) and the flows of a plant driven by flow steps, one sample per 4 s."""
    plant = CONFIG.model.tanks().with_changes(gamma_a=gamma[0], gamma_b=gamma[1])
    h = tuple(steady_state_levels(STEPS_M3S[0], plant))
    out = []
    for k in range(cycles):
        q = STEPS_M3S[(k // 15) % len(STEPS_M3S)]
        out.append((4.0 * k, h, q))
        h = integrate(h, q, plant, 4.0)
    return out


def test_the_fit_over_the_window_is_the_least_squares_solution():
    check = GainSignCheck(CONFIG.model.tanks(), 4.0)
    balances = PairBalances(CONFIG.model.tanks())
    rows = []
    previous = None
    for t, h, q in _fed((0.6, 0.6), 200):
        flows = previous if previous is not None else q  # the flows the pumps had since the sample before
        check.add(t, h, flows)
        rows.append(balances.sample(t, *h, *flows))
        previous = q
        if len(rows) >= check.window:
            x = np.array(rows[-check.window:])
            design = np.column_stack([np.ones(len(x)), x[:, 0], x[:, 1], x[:, 2]])
            (_, alpha, beta, _), *_ = np.linalg.lstsq(design, x[:, 3], rcond=None)
            # Within 1 % of DET_MARGIN (0.1): the check's ridge on S (noise-free, S is nearly all
            # rounding) moves the solution by up to ~1e-4 where lstsq has none.
            assert abs(check.last[2] - (alpha - beta) / 2) < 1e-3, t
    assert check.last[2] < -0.1  # the plant's 1 - 0.6 - 0.6 = -0.2, against the model's +0.5


def test_a_level_that_is_not_measured_restarts_the_window():
    check = GainSignCheck(CONFIG.model.tanks(), 4.0)
    data = _fed((0.6, 0.6), 2 * check.window)
    for t, h, q in data[: check.window]:
        check.add(t, h, q)
    assert check.last is not None
    before = check.last
    check.add(data[check.window][0], (float("nan"),) + data[check.window][1][1:], data[check.window][2])
    for t, h, q in data[check.window + 1: 2 * check.window - 1]:
        check.add(t, h, q)
    assert check.last == before  # no verdict until a whole window after the gap
