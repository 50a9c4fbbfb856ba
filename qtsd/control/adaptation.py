"""The online estimate of the split ratios gamma_a and gamma_b and the outlets a2 and a4, and the advice
it gives the model.

Pure: no I/O, no clock; the caller gives each sample's time. The physics is the gain check's
(qtsd/safety/gain.py, which this room may not import: control and safety sit side by side):
eq. (1) summed over each coupled pair cancels the flow through the wall, and with the outflows
through a2 and a4 from the measured h2 and h4 (ERRATA.md, eq. (5)) and d12, d34 whatever else
flows in or out of a pair (a leak, a moved valve, a transmitter's bias: unknown),

    d/dt (A1 h1 + A2 h2) + a2 sqrt(2 g h2) = (1 - gamma_a) q1 + gamma_b q2 + d12
    d/dt (A3 h3 + A4 h4) + a4 sqrt(2 g h4) = gamma_a q1 + (1 - gamma_b) q2 + d34.

Integrated since the window's start (the levels' noise stays white in the integral), the pairs'
difference Z and sum S give

    Z = z0 + alpha Q1 + beta Q2 + kappa S,  alpha = 1 - 2 gamma_a,  beta = 2 gamma_b - 1,

where S = D12 + D34 measures the unknown flows outright and kappa is their split between the
pairs, taken as constant over the window (+1: in T1 or T2, -1: in T3 or T4). So an outflow
the model does not know (a leak, a valve moved) lands in kappa S, not in gamma_a and gamma_b.

The window: the last WINDOW_S of samples, least squares afresh every FIT_EVERY_S (numpy; a few
tens of microseconds). A window restarts on anything that breaks the balance: a level not
measured, a flow not known, a gap in the samples.

The fit: least squares corrected for the noise S carries (S is made of the levels; see _fit).
The interval: 95 % (Z_95) on each gamma from the least squares' standard errors, the residual's
variance taken as at least RESIDUAL_FLOOR_M of level per tank (below that a noise-free run would
rest its verdict on the ADC's step) and inflated for the residuals' lag-1 autocorrelation rho by
sqrt((1 + rho) / (1 - rho)) (the variance of a mean of an AR(1) series): a mismatch the fit does
not model drifts in the integral and makes the plain standard errors overconfident.

Measured (tests/control/test_adaptation.py's plant: Table II's gammas 0.40/0.35, 0.5 mm noise, each
pump stepped at random every 40 s, 4 s period): both intervals held the truth on 94 % of confident
fits without a leak (20 seeds, 591 fits) and 89 % with a 3 mm^2 leak in one tank from 0 s or 600 s
(6 seeds x 4 tanks, 693 fits); two independent 95 % intervals hold jointly 90 % of the time.

Excitation: the fit is informative only when each pump's integrated flow moved independently of
the other's and of S. Its measure is the part of Q1 (and of Q2) the other regressors do not explain,
as RMS water over the window, in metres of level of one tank; below EXCITATION_MIN_M on either pump
the data say nothing about the split and the estimate that stands does not move.

What the split-only fit cannot tell: two unknown flows of opposite split that start in one window,
and an outlet area the model has wrong (its outflow error follows sqrt(h2), not a constant split).

With ``outlets`` (the controller's: model.adaptation estimates both), the outlets a2 and a4 are
estimated too, from each pair's balance on its own, the split shared between the two:

    V12 - Q1 = v0 - gamma_a Q1 + gamma_b Q2 - a2 O2,   V34 - Q2 = w0 + gamma_a Q1 - gamma_b Q2 - a4 O4,

V12 = A1 h1 + A2 h2, O2 the integral of sqrt(2 g h2) (trapezoids), the same for the other pair.
Identifiable from trusted levels and applied flows: gamma_a, gamma_b, a2 and a4, when the pumps'
flows and the outflows through a2 and a4 moved independently over the window (the excitation test:
each outlet's independent outflow, a2 times O2's part the other regressors do not explain, at least
OUTLET_EXCITATION_MIN_M of one tank's level, RMS). Not identifiable here: the wall holes a1 and a3,
which the pair balances cancel (they need one tank's balance and the noisier sqrt(h1 - h2)); they
stay the configured ones. The unknown flow: one out of T2 or T4 to the reservoir (a leak, a valve
moved) is an outlet the model does not know and is learned as one (a2 or a4 grows by it); one out of
T1 or T3 goes to the pair's outlet too and moves the split by about 0.02 (a 3 mm^2 leak); a constant
inflow or a transmitter's bias has no regressor and biases the fit (the split-only fit's kappa S
needs the outlets known). Measured (tests/control/test_adaptation_outlets.py's plant: gammas 0.33/0.42,
a2 6.6 and a4 6.1 mm^2, the same noise and steps): each of the four intervals held the truth on 89-93 %
of confident fits (six seeds, 127 fits).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from qtsd.plant.physics import TankParameters

WINDOW_S = 300.0  # the regression's window (a sliding window, no forgetting factor)
FIT_EVERY_S = 40.0  # a fit of the window this often once it is full
Z_95 = 1.96  # the normal quantile of a two-sided 95 % interval; the window holds ~75 samples or more
RESIDUAL_FLOOR_M = 1e-4  # as the gain check's: 0.1 mm per tank, below a transmitter's accuracy
MAX_INFLATION = 10.0  # the autocorrelation's inflation of the interval at most this (rho near 1)
# Each pump's independent water over the window at least this much of one tank's level (RMS): 2 mm,
# four times the 0.5 mm noise of Table II's readings; a pump held at one flow moves none.
EXCITATION_MIN_M = 2e-3
MAX_HALF_WIDTH = 0.03  # confident: both 95 % half-widths at most this
GAMMA_BOUNDS = (0.05, 0.95)  # an estimate outside is not advised (a valve no rig has)
CORRECTION_MAX = 0.7  # S's noise comes off its sum of squares at most to this fraction (see _fit)
GAP_FACTOR = 1.5  # a sample more than this many periods after the one before restarts the window
# The outlets a2, a4 (see _fit_outlets): each one's independent outflow over the window at least this much
# of one tank's level (RMS): 1 mm, twice the noise, half the pumps' EXCITATION_MIN_M (the tanks smooth the
# outflow the pumps' water drives: a window of 2 mm of pump excitation moved the outflows by 1.5 mm in
# the closed loop of Table II); confident: each 95 % half-width at most this
# fraction of the estimate; an estimate outside OUTLET_BOUNDS_M2 is not advised (a third to three times
# Table I's outlets, 6.0 and 6.7 mm^2: a hole no valve of the rig makes).
OUTLET_EXCITATION_MIN_M = 1e-3
MAX_OUTLET_HALF_WIDTH = 0.05
OUTLET_BOUNDS_M2 = (2e-6, 2e-5)


@dataclass(frozen=True)
class SplitEstimate:
    """One fit of the window: the split ratios, their 95 % half-widths, and how informative the data were;
    with outlets, also the outlet areas a2 and a4 (None: not estimated)."""
    t_s: float  # the last sample's time
    gamma_a: float
    gamma_b: float
    half_width_a: float  # 95 %
    half_width_b: float
    excitation_m: tuple[float, float]  # per pump: RMS independent water over the window, m of one tank
    samples: int
    outlet_areas_m2: tuple[float, float] | None = None  # a2, a4
    outlet_half_widths_m2: tuple[float, float] | None = None  # 95 %
    outlet_excitation_m: tuple[float, float] | None = None  # per outlet: RMS independent outflow, m of one tank

    @property
    def excited(self) -> bool:
        """The data were informative: both pumps (and, when estimated, both outflows) moved independently enough."""
        if self.outlet_excitation_m is not None and min(self.outlet_excitation_m) < OUTLET_EXCITATION_MIN_M:
            return False
        return min(self.excitation_m) >= EXCITATION_MIN_M

    @property
    def confident(self) -> bool:
        """Informative, both split intervals at most MAX_HALF_WIDTH and the outlets' at most
        MAX_OUTLET_HALF_WIDTH of the estimate."""
        if not (self.excited and max(self.half_width_a, self.half_width_b) <= MAX_HALF_WIDTH):
            return False
        if self.outlet_areas_m2 is None:
            return True
        widths = self.outlet_half_widths_m2 or (math.inf, math.inf)
        return all(w <= MAX_OUTLET_HALF_WIDTH * a for a, w in zip(self.outlet_areas_m2, widths))

    def covers(self, gamma_a: float, gamma_b: float, outlet_areas_m2=None) -> bool:
        """Both intervals hold the given split (and, given a1..a4 and estimated, a2 and a4 theirs)."""
        split = abs(gamma_a - self.gamma_a) <= self.half_width_a and abs(gamma_b - self.gamma_b) <= self.half_width_b
        if outlet_areas_m2 is None or self.outlet_areas_m2 is None:
            return split
        given = (outlet_areas_m2[1], outlet_areas_m2[3])
        widths = self.outlet_half_widths_m2 or (math.inf, math.inf)
        return split and all(abs(g - a) <= w for g, a, w in zip(given, self.outlet_areas_m2, widths))

    def describe(self) -> str:
        """The estimate and its 95 % intervals, in words for an event."""
        text = (f"gamma_a {self.gamma_a:.3f} +- {self.half_width_a:.3f}, gamma_b {self.gamma_b:.3f} +- "
                f"{self.half_width_b:.3f}")
        if self.outlet_areas_m2 is not None:
            (a2, a4), (w2, w4) = self.outlet_areas_m2, self.outlet_half_widths_m2 or (math.inf, math.inf)
            text += f", a2 {a2 * 1e6:.3f} +- {w2 * 1e6:.3f} mm^2, a4 {a4 * 1e6:.3f} +- {w4 * 1e6:.3f} mm^2"
        return text + " (95 %)"


class SplitEstimator:
    """gamma_a and gamma_b (with ``outlets``, also a2 and a4) from trusted levels and applied flows, over a
    sliding window (see the module)."""

    def __init__(self, tanks: TankParameters, period_s: float, window_s: float = WINDOW_S,
                 fit_every_s: float = FIT_EVERY_S, outlets: bool = False):
        self.period_s = period_s
        self.window = max(10, round(window_s / period_s))
        self.fit_every = max(1, round(fit_every_s / period_s))
        self.outlets = outlets
        self._areas = np.array(tanks.tank_areas_m2)
        self._sqrt_2g = math.sqrt(2.0 * tanks.gravity_m_s2)
        self._a2, self._a4 = tanks.outlet_areas_m2[1], tanks.outlet_areas_m2[3]  # the configured ones
        self._tank_m2 = float(np.mean(self._areas))
        self._floor_m3 = RESIDUAL_FLOOR_M * float(np.sqrt(np.sum(self._areas ** 2)))
        self.latest: SplitEstimate | None = None  # the last fit, informative or not
        self.standing: SplitEstimate | None = None  # the last informative fit: the estimate that stands
        self.restart()

    def restart(self) -> None:
        """Anything broke the balance: a new window from the next sample (the standing estimate stays)."""
        # per sample: t, Q1, Q2 (the pumps' water since the window's start), A1 h1 + A2 h2, A3 h3 + A4 h4,
        # and O2, O4, the integrals of sqrt(2 g h2) and sqrt(2 g h4) (an outlet's outflow per its area)
        self._samples: deque[tuple[float, ...]] = deque(maxlen=self.window)
        self._t_s = math.nan
        self._speeds = (0.0, 0.0)
        self._q1 = self._q2 = self._o2 = self._o4 = 0.0
        self._since_fit = 0

    def add(self, t_s: float, levels_m, flows_m3s) -> SplitEstimate | None:
        """One sample (see sample()), and the window's fit when one is due: the new fit, else None."""
        return self.fit() if self.sample(t_s, levels_m, flows_m3s) else None

    def sample(self, t_s: float, levels_m, flows_m3s) -> bool:
        """One sample: the levels measured at t_s (NaN: not trusted) and the pump flows since the sample
        before (None or NaN: unknown). True when a fit of the window is due (fit(); the controller
        leaves it until the cycle's outputs are written)."""
        h = [float(v) for v in levels_m]
        q = (math.nan, math.nan) if flows_m3s is None else (float(flows_m3s[0]), float(flows_m3s[1]))
        if not all(math.isfinite(v) for v in (*h, *q)):
            self.restart()
            return False
        if self._samples and not (0.0 < t_s - self._t_s <= GAP_FACTOR * self.period_s):
            self.restart()
        h = [v if v > 0.0 else 0.0 for v in h]  # a reading below 0: an empty tank
        v2, v4 = self._sqrt_2g * math.sqrt(h[1]), self._sqrt_2g * math.sqrt(h[3])
        if math.isfinite(self._t_s) and self._samples:
            dt = t_s - self._t_s
            self._q1 += q[0] * dt
            self._q2 += q[1] * dt
            self._o2 += (v2 + self._speeds[0]) / 2.0 * dt  # trapezoids
            self._o4 += (v4 + self._speeds[1]) / 2.0 * dt
        self._t_s, self._speeds = t_s, (v2, v4)
        A = self._areas
        self._samples.append((t_s, self._q1, self._q2, A[0] * h[0] + A[1] * h[1], A[2] * h[2] + A[3] * h[3],
                              self._o2, self._o4))
        if len(self._samples) < self.window:
            return False
        self._since_fit += 1  # samples since the window was first full
        return (self._since_fit - 1) % self.fit_every == 0

    def fit(self) -> SplitEstimate:
        """The fit of the window as it stands (full: sample() said so); it becomes the latest, and the
        standing estimate when it is informative."""
        fit = self._fit_outlets(self._t_s) if self.outlets else self._fit(self._t_s)
        self.latest = fit
        if fit.excited:
            self.standing = fit
        return fit

    def _fit(self, t_s: float) -> SplitEstimate:
        """Corrected least squares. S is made of the levels, as Z is: its noise is a regressor's noise
        (errors in variables), and plain least squares would shrink kappa toward 0 and, through S's
        near-collinearity with Q1 and Q2, move alpha and beta with it (a 3 mm^2 leak in T1 gave
        gamma_a 0.46 on a 0.40 plant). S's signal, the integral of the unknown flows, is smooth, so
        its second differences are its noise's: var(noise) = mean((d2 S)^2) / 6 for white noise, and
        mean(d2 S d2 Z) / 6 its covariance with Z's. Both come off the normal equations (the method
        of moments), the S entry at most to CORRECTION_MAX of itself."""
        raw = np.array(self._samples)
        pair12, pair34 = raw[:, 3] + self._a2 * raw[:, 5], raw[:, 4] + self._a4 * raw[:, 6]
        data = np.column_stack((raw[:, 1], raw[:, 2], pair12 + pair34 - raw[:, 1] - raw[:, 2], pair12 - pair34))
        d2 = np.diff(data[:, 2:4], n=2, axis=0)
        n = len(data)
        noise_ss = float(d2[:, 0] @ d2[:, 0]) / 6.0 / len(d2)
        noise_sz = float(d2[:, 0] @ d2[:, 1]) / 6.0 / len(d2)
        data = data - data.mean(axis=0)  # z0 and the means out
        X, z = data[:, :3], data[:, 3]
        scale = np.sqrt(np.sum(X * X, axis=0))
        scale[scale == 0.0] = 1.0
        Xs = X / scale
        gram = Xs.T @ Xs
        moment = Xs.T @ z
        gram[2, 2] -= min(n * noise_ss / scale[2] ** 2, CORRECTION_MAX * gram[2, 2])
        moment[2] -= n * noise_sz / scale[2]
        try:
            inv = np.linalg.inv(gram + 1e-12 * np.eye(3))
        except np.linalg.LinAlgError:
            inv = np.full((3, 3), np.inf)
        theta = (inv @ moment) / scale
        resid = z - X @ theta
        rr = float(resid @ resid)
        s2 = max(rr / max(n - 4, 1), self._floor_m3 ** 2)
        rho = float(resid[1:] @ resid[:-1]) / rr if rr > 0.0 else 0.0
        rho = min(max(rho, 0.0), 0.98)
        inflation = min(math.sqrt((1.0 + rho) / (1.0 - rho)), MAX_INFLATION)
        diag = np.diag(inv @ (Xs.T @ Xs) @ inv) / scale ** 2  # var(theta_j) / s2
        se = np.sqrt(np.maximum(s2 * diag, 0.0)) * inflation
        excitation = (_independent_rms(X, 0) / self._tank_m2, _independent_rms(X, 1) / self._tank_m2)
        if min(excitation) < EXCITATION_MIN_M:  # not informative: no estimate to speak of
            return SplitEstimate(t_s, math.nan, math.nan, math.inf, math.inf, excitation, n)
        alpha, beta = float(theta[0]), float(theta[1])
        ok = all(math.isfinite(v) for v in (alpha, beta, *se[:2]))
        if not ok:  # no solution: nothing informative
            return SplitEstimate(t_s, math.nan, math.nan, math.inf, math.inf, (0.0, 0.0), n)
        return SplitEstimate(t_s, (1.0 - alpha) / 2.0, (1.0 + beta) / 2.0, Z_95 * float(se[0]) / 2.0,
                             Z_95 * float(se[1]) / 2.0, excitation, n)

    def _fit_outlets(self, t_s: float) -> SplitEstimate:
        """gamma_a, gamma_b, a2 and a4 from the two pairs' balances, each on its own, stacked with the
        split shared (see the module). Plain least squares: O2 and O4 are integrals of the levels, which
        smooth their noise away (0.5 mm moves O2 by a few hundredths of a per cent of its swing)."""
        raw = np.array(self._samples)
        n = len(raw)
        _, Q1, Q2, V12, V34, O2, O4 = (raw - raw.mean(axis=0)).T  # each pair's intercept out
        zero = np.zeros(n)
        y = np.concatenate((V12 - Q1, V34 - Q2))
        X = np.column_stack((np.concatenate((-Q1, Q1)), np.concatenate((Q2, -Q2)), np.concatenate((-O2, zero)),
                             np.concatenate((zero, -O4))))
        scale = np.sqrt(np.sum(X * X, axis=0))
        scale[scale == 0.0] = 1.0
        Xs = X / scale
        try:
            inv = np.linalg.inv(Xs.T @ Xs + 1e-12 * np.eye(X.shape[1]))
        except np.linalg.LinAlgError:
            inv = np.full((X.shape[1], X.shape[1]), np.inf)
        theta = (inv @ (Xs.T @ y)) / scale
        resid = y - X @ theta
        r12, r34 = resid[:n], resid[n:]
        rr = float(resid @ resid)
        floor = RESIDUAL_FLOOR_M * float(np.sqrt(np.sum(self._areas[:2] ** 2)))  # one pair's
        s2 = max(rr / max(2 * n - 2 - X.shape[1], 1), floor ** 2)
        rho = float(r12[1:] @ r12[:-1] + r34[1:] @ r34[:-1]) / rr if rr > 0.0 else 0.0
        rho = min(max(rho, 0.0), 0.98)
        inflation = min(math.sqrt((1.0 + rho) / (1.0 - rho)), MAX_INFLATION)
        se = np.sqrt(np.maximum(s2 * np.diag(inv), 0.0)) / scale * inflation
        # each column's part the others do not explain, as RMS: its squares sum to 1 / (X'X)^-1_jj
        independent = np.sqrt(np.maximum(1.0 / np.diag(inv), 0.0) / len(y)) * scale
        m2 = self._tank_m2
        excitation = (float(independent[0]) / m2, float(independent[1]) / m2)
        outflow = (float(independent[2]) * math.sqrt(2.0) * self._a2 / m2,  # O2 is in half of the rows
                   float(independent[3]) * math.sqrt(2.0) * self._a4 / m2)
        if min(excitation) < EXCITATION_MIN_M or min(outflow) < OUTLET_EXCITATION_MIN_M:
            return SplitEstimate(t_s, math.nan, math.nan, math.inf, math.inf, excitation, n,
                                 (math.nan, math.nan), (math.inf, math.inf), outflow)
        if not all(math.isfinite(v) for v in (*theta[:4], *se[:4])):  # no solution: nothing informative
            return SplitEstimate(t_s, math.nan, math.nan, math.inf, math.inf, (0.0, 0.0), n,
                                 (math.nan, math.nan), (math.inf, math.inf), (0.0, 0.0))
        w = Z_95 * se
        return SplitEstimate(t_s, float(theta[0]), float(theta[1]), float(w[0]), float(w[1]), excitation, n,
                             (float(theta[2]), float(theta[3])), (float(w[2]), float(w[3])), outflow)


def _independent_rms(X: np.ndarray, j: int) -> float:
    """RMS of column j of the centred X less its least-squares fit on the other columns (rank-aware)."""
    others = np.delete(X, j, axis=1)
    coef = np.linalg.lstsq(others, X[:, j], rcond=1e-10)[0]
    rest = X[:, j] - others @ coef
    return float(np.sqrt(rest @ rest / len(rest)))


@dataclass(frozen=True)
class Advice:
    """What adopting the standing estimate would do to the model: its verdict and its sentence."""
    verdict: str  # "none" (no informative fit), "hold" (the model is inside the interval or not confident),
    # "adopt" (confident, inside the bounds, away from the model), "refuse_sign" (the steady-state gain's
    # sign would change: the gain alarm's business), "refuse_bounds" (outside GAMMA_BOUNDS or OUTLET_BOUNDS)
    sentence: str
    gamma_a: float = math.nan  # the split adoption would take (NaN: none)
    gamma_b: float = math.nan
    half_width_a: float = math.nan  # and its 95 % half-widths
    half_width_b: float = math.nan
    outlet_areas_m2: tuple[float, float] | None = None  # a2, a4 adoption would take (None: the model's stay)
    outlet_half_widths_m2: tuple[float, float] | None = None

    def tank_changes(self, tanks: TankParameters) -> dict:
        """The changes adoption makes to the model's ``tanks`` (TankParameters.with_changes)."""
        changes: dict[str, object] = {"gamma_a": self.gamma_a, "gamma_b": self.gamma_b}
        if self.outlet_areas_m2 is not None:
            a1, _, a3, _ = tanks.outlet_areas_m2
            changes["outlet_areas_m2"] = (a1, self.outlet_areas_m2[0], a3, self.outlet_areas_m2[1])
        return changes

    def adopted(self, old: TankParameters) -> str:
        """The adoption's event: the old and new parameters and the intervals (a model without them, as a
        replay takes the log's: its sentence instead)."""
        def pm(width: float, scale: float = 1.0) -> str:
            return "" if math.isnan(width) else f" (+- {width * scale:.3f})"

        text = (f"adopted: the model's gamma_a {old.gamma_a:.3f} -> {self.gamma_a:.3f}{pm(self.half_width_a)}, "
                f"gamma_b {old.gamma_b:.3f} -> {self.gamma_b:.3f}{pm(self.half_width_b)}")
        if self.outlet_areas_m2 is not None:
            olds = (old.outlet_areas_m2[1], old.outlet_areas_m2[3])
            text += "".join(f", {name} {o * 1e6:.3f} -> {a * 1e6:.3f}{pm(w, 1e6)} mm^2" for name, o, a, w
                            in zip(("a2", "a4"), olds, self.outlet_areas_m2, self.outlet_half_widths_m2 or (math.nan,) * 2))
        return text + (f" ({self.sentence})" if math.isnan(self.half_width_a) else ", 95 % intervals")


def advise(model_gamma_a: float, model_gamma_b: float, estimate: SplitEstimate | None,
           model_outlet_areas_m2=None) -> Advice:
    """The advice on a model with split (model_gamma_a, model_gamma_b) from the standing estimate; given
    the model's outlet areas a1..a4 and an estimate of a2 and a4, on those too."""
    model = f"gamma_a {model_gamma_a:.3f}, gamma_b {model_gamma_b:.3f}"
    # the estimate's a2 and a4, when there is one and the model's outlets are given: then they count
    outlets = estimate.outlet_areas_m2 if estimate is not None and model_outlet_areas_m2 is not None else None
    if outlets is not None:
        model += f", a2 {model_outlet_areas_m2[1] * 1e6:.3f} mm^2, a4 {model_outlet_areas_m2[3] * 1e6:.3f} mm^2"
    if estimate is None:
        return Advice("none", f"no informative window yet: the model keeps {model}")
    if not estimate.confident:
        return Advice("hold", f"estimate {estimate.describe()} not confident (half-width above "
                              f"{MAX_HALF_WIDTH}{f' or {MAX_OUTLET_HALF_WIDTH:.0%} of an outlet' if outlets is not None else ''}): "
                              f"the model keeps {model}")
    if estimate.covers(model_gamma_a, model_gamma_b, model_outlet_areas_m2 if outlets is not None else None):
        return Advice("hold", f"estimate {estimate.describe()} holds the model's {model}: nothing to change")
    lo, hi = GAMMA_BOUNDS
    if not (lo <= estimate.gamma_a <= hi and lo <= estimate.gamma_b <= hi):
        return Advice("refuse_bounds", f"estimate {estimate.describe()} outside the bounds [{lo}, {hi}]: "
                                       f"not adopted, the model keeps {model}")
    lo, hi = OUTLET_BOUNDS_M2
    if outlets is not None and not all(lo <= a <= hi for a in outlets):
        return Advice("refuse_bounds", f"estimate {estimate.describe()} outside the outlets' bounds [{lo * 1e6:g}, "
                                       f"{hi * 1e6:g}] mm^2: not adopted, the model keeps {model}")
    det_model = 1.0 - model_gamma_a - model_gamma_b
    det_est = 1.0 - estimate.gamma_a - estimate.gamma_b
    if det_model * det_est <= 0.0:
        return Advice("refuse_sign", f"estimate {estimate.describe()} changes the sign of 1 - gamma_a - gamma_b "
                                     f"({det_model:+.3f} to {det_est:+.3f}), the steady-state gain's: "
                                     f"never adopted (the gain alarm's business); the model keeps {model}")
    new = f"gamma_a {estimate.gamma_a:.3f}, gamma_b {estimate.gamma_b:.3f}"
    if outlets is not None:
        new += f", a2 {outlets[0] * 1e6:.3f} mm^2, a4 {outlets[1] * 1e6:.3f} mm^2"
    return Advice("adopt", f"adoption would change the model's {model} to {new} (estimate {estimate.describe()})",
                  estimate.gamma_a, estimate.gamma_b, estimate.half_width_a, estimate.half_width_b,
                  outlets, estimate.outlet_half_widths_m2 if outlets is not None else None)
