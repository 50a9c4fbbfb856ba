"""Least-squares fits with confidence intervals: the statistics of the identification.

Pure functions on numpy arrays. Every estimate comes with its standard error
from the regression and a two-sided confidence interval from Student's t with
the fit's degrees of freedom (scipy.stats), so that a short or noisy
experiment shows a wide interval instead of a confident wrong number. A
regressor made of the same noisy readings as y (the wall test) gives its
noise map, and the covariance counts that noise too (least_squares).
``significant`` judges a term the physics leaves out (issue 22's unmodelled flow).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy import stats

CONFIDENCE = 0.95


@dataclass(frozen=True)
class Estimate:
    """One identified number: value, standard error and its confidence interval."""

    value: float
    std_error: float
    dof: int  # degrees of freedom of the t distribution behind the interval

    @property
    def half_width(self) -> float:
        return float(stats.t.ppf(0.5 + CONFIDENCE / 2, self.dof)) * self.std_error

    @property
    def interval(self) -> tuple[float, float]:
        return (self.value - self.half_width, self.value + self.half_width)

    def scaled(self, factor: float) -> "Estimate":
        """The estimate of factor * x (the interval scales with |factor|)."""
        return Estimate(self.value * factor, self.std_error * abs(factor), self.dof)


def least_squares(X: np.ndarray, y: np.ndarray, w: np.ndarray | None = None, noise_map: np.ndarray | None = None):
    """Weighted linear least squares: (beta, covariance, residuals, dof).

    Weights are relative (inverse variances up to one common factor); the
    covariance takes that factor from the weighted residuals.

    ``noise_map`` (n x m, ordinary least squares only): the residual is noise_map @ e with e
    independent readings' noise of one common variance, for a regressor computed from the same
    noisy readings as y (the wall test's integral). The covariance is then the sandwich
    (X'X)^-1 X' S X (X'X)^-1 with S = noise_map noise_map' times the variance, which
    E[r'r] = variance * trace((I - H) S) takes from the residuals.
    """
    n, p = X.shape
    dof = n - p
    if dof < 1:
        raise ValueError(f"{n} samples cannot fit {p} parameters with a residual")
    if noise_map is not None and w is not None:
        raise ValueError("a noise map is for ordinary least squares, without weights")
    w = np.ones(n) if w is None else np.asarray(w, float)
    sw = np.sqrt(w)
    beta, *_ = np.linalg.lstsq(X * sw[:, None], y * sw, rcond=None)
    residuals = y - X @ beta
    if noise_map is None:
        sigma2 = float(np.sum(w * residuals**2) / dof)
        return beta, sigma2 * np.linalg.inv((X * w[:, None]).T @ X), residuals, dof
    inv = np.linalg.inv(X.T @ X)
    S = noise_map @ noise_map.T
    hat = X @ inv @ X.T
    sigma2 = float(residuals @ residuals) / float(np.trace(S) - np.trace(hat @ S))
    return beta, sigma2 * inv @ X.T @ S @ X @ inv, residuals, dof


# How sure a fit must be that a term the physics leaves out is there before it says so: 99.9 %,
# so that a rig that matches the model hears it about once in a thousand fits.
NOTE_CONFIDENCE = 0.999


def significant(e: Estimate, confidence: float = NOTE_CONFIDENCE) -> bool:
    """Whether ``e`` is away from 0 beyond its two-sided ``confidence`` interval."""
    return e.std_error > 0.0 and abs(e.value) > float(stats.t.ppf(0.5 + confidence / 2, e.dof)) * e.std_error


@dataclass(frozen=True)
class SharedFit:
    """y = intercept_k + X @ beta over several segments k (repeats of one experiment)."""

    shared: tuple[Estimate, ...]  # one per column of X
    intercepts: tuple[float, ...]
    residuals: np.ndarray  # y - fit, all segments concatenated
    samples: int

    @property
    def slope(self) -> Estimate:
        return self.shared[0]


def shared_fit(segments: list[tuple[np.ndarray, np.ndarray, np.ndarray]], noise_maps=None) -> SharedFit:
    """Weighted least squares over segments that share the coefficients of their regressors.

    ``segments`` holds (X, y, weight) per segment, X with one column per shared coefficient (or
    one-dimensional: a single column). Each segment keeps its own intercept (every repeat of a
    drain starts at its own level) while the coefficients, the physical constants, are common.
    ``noise_maps``: one per segment, see least_squares (the segments' noise is independent).
    """
    columns = [np.asarray(s[0], float).reshape(len(s[1]), -1) for s in segments]
    p = columns[0].shape[1]
    y = np.concatenate([s[1] for s in segments])
    w = np.concatenate([s[2] for s in segments])
    X = np.zeros((len(y), p + len(segments)))
    start = 0
    for k, c in enumerate(columns):
        X[start:start + len(c), :p] = c
        X[start:start + len(c), p + k] = 1.0
        start += len(c)
    if noise_maps is None:
        beta, cov, residuals, dof = least_squares(X, y, w)
    else:
        beta, cov, residuals, dof = least_squares(X, y, None, _block_diagonal(noise_maps))
    shared = tuple(Estimate(float(beta[j]), math.sqrt(cov[j, j]), dof) for j in range(p))
    return SharedFit(shared, tuple(beta[p:]), residuals, len(y))


def _block_diagonal(blocks) -> np.ndarray:
    out = np.zeros((sum(b.shape[0] for b in blocks), sum(b.shape[1] for b in blocks)))
    r = c = 0
    for b in blocks:
        out[r:r + b.shape[0], c:c + b.shape[1]] = b
        r, c = r + b.shape[0], c + b.shape[1]
    return out


def shared_slope_fit(segments: list[tuple[np.ndarray, np.ndarray, np.ndarray]]) -> SharedFit:
    """Straight lines y = intercept_k + slope * t that share one slope; ``segments``: (t, y, weight)."""
    return shared_fit(segments)


@dataclass(frozen=True)
class LineFit:
    """y = intercept + slope * x, with the covariance of the two."""

    slope: Estimate
    intercept: Estimate
    covariance: np.ndarray  # 2 x 2 over (intercept, slope)
    residuals: np.ndarray


def line_fit(x: np.ndarray, y: np.ndarray) -> LineFit:
    """Ordinary least squares of a straight line; needs three points or more for an interval."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    if np.ptp(x) == 0.0:
        raise ValueError("all points at one x cannot fit a line")
    beta, cov, residuals, dof = least_squares(np.column_stack([np.ones_like(x), x]), y)
    return LineFit(Estimate(float(beta[1]), math.sqrt(cov[1, 1]), dof),
                   Estimate(float(beta[0]), math.sqrt(cov[0, 0]), dof), cov, residuals)


def proportional_fit(x: np.ndarray, y: np.ndarray) -> tuple[Estimate, np.ndarray]:
    """y = c * x through the origin; returns the estimate of c and the residuals."""
    x, y = np.asarray(x, float), np.asarray(y, float)
    dof = len(x) - 1
    if dof < 1:
        raise ValueError(f"{len(x)} point(s) cannot fit a proportion with a residual")
    sxx = float(x @ x)
    c = float(x @ y) / sxx
    residuals = y - c * x
    sigma2 = float(residuals @ residuals / dof)
    return Estimate(c, math.sqrt(sigma2 / sxx), dof), residuals


def ratio_of(numerator: Estimate, denominator: Estimate, covariance: float, dof: int) -> Estimate:
    """n / d with its standard error by the delta method (first-order propagation)."""
    r = numerator.value / denominator.value
    var = (numerator.std_error**2 - 2 * r * covariance + r**2 * denominator.std_error**2) / denominator.value**2
    return Estimate(r, math.sqrt(max(var, 0.0)), dof)
