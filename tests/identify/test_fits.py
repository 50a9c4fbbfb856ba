"""qtsd.identify.fits: the intervals' arithmetic against what repeated noise really does.

Expected values come from drawing the noise many times (numpy's generator, fixed seed), not from
the fit's own formulas.
"""

import numpy as np
import pytest

from qtsd.identify.fits import least_squares, significant, Estimate


def test_a_noise_map_of_independent_readings_gives_the_ordinary_covariance():
    rng = np.random.default_rng(1)
    t = np.linspace(0.0, 60.0, 40)
    X = np.column_stack([np.ones_like(t), t])
    y = 0.1 - 1e-3 * t + rng.normal(0.0, 5e-4, len(t))
    _, plain, _, _ = least_squares(X, y)
    _, mapped, _, _ = least_squares(X, y, noise_map=np.eye(len(t)))
    assert mapped == pytest.approx(plain, rel=1e-9)


def test_a_noise_map_gives_the_spread_of_a_slope_whose_residual_noise_adds_up():
    # The residual is a random walk of the readings' noise plus the reading's own: the ordinary
    # covariance is too narrow for it, the noise map's is the spread over 2000 draws of the noise.
    rng = np.random.default_rng(2)
    n = 30
    t = np.arange(n, dtype=float)
    X = np.column_stack([np.ones(n), t])
    walk = np.tril(np.ones((n, n))) * 0.5
    M = np.hstack([np.eye(n), walk])
    slopes, mapped_se, plain_se = [], [], []
    for _ in range(2000):
        y = 2.0 + 0.1 * t + M @ rng.normal(0.0, 1e-3, 2 * n)
        beta, cov, _, _ = least_squares(X, y, noise_map=M)
        _, plain, _, _ = least_squares(X, y)
        slopes.append(beta[1])
        mapped_se.append(np.sqrt(cov[1, 1]))
        plain_se.append(np.sqrt(plain[1, 1]))
    spread = np.std(slopes)
    assert np.sqrt(np.mean(np.square(mapped_se))) == pytest.approx(spread, rel=0.1)
    assert np.sqrt(np.mean(np.square(plain_se))) < 0.7 * spread  # what the wall test's a1 interval had


def test_a_term_is_significant_only_beyond_its_999_interval():
    # t(0.9995, 100) = 3.390 (scipy.stats; tables of Student's t agree to the third decimal)
    assert significant(Estimate(3.40, 1.0, 100)) and not significant(Estimate(3.38, 1.0, 100))
    assert significant(Estimate(-3.40, 1.0, 100))
    assert not significant(Estimate(1.0, 0.0, 100))  # no spread at all: nothing to judge by
