"""The model-validity check: does the measured response have the sign of the model's steady-state gain?

Pure: no I/O, no clock. Eq. (1) summed over each coupled pair cancels the flow through the
wall, so the water of T1+T2 and of T3+T4 obeys, with the outflows through a2 and a4 from the
measured h2 and h4 (ERRATA.md, eq. (5) and its inverse) and d12, d34 whatever else flows in or
out of each pair (a leak, an outlet that is not the model's, a pump that does not deliver, a
transmitter's bias: all unknown):

    d/dt (A1 h1 + A2 h2) + a2 sqrt(2 g h2) = (1 - gamma_a) q1 + gamma_b q2 + d12
    d/dt (A3 h3 + A4 h4) + a4 sqrt(2 g h4) = gamma_a q1 + (1 - gamma_b) q2 + d34

Integrated (the integral method: the levels' noise stays white, where a difference quotient would
amplify it), their difference is

    Z(t) = alpha Q1(t) + beta Q2(t) + D12(t) - D34(t),  alpha = 1 - 2 gamma_a,  beta = 2 gamma_b - 1,

and their sum carries no gamma at all, so it measures the unknown flows outright:

    S(t) = (pair 1's balance) + (pair 2's balance) - Q1 - Q2 = D12(t) + D34(t).

What the difference cannot tell is how the unknown flow splits between the pairs. The fit takes
that split as constant over its window: kappa is +1 for a leak, an outlet or a transmitter's bias
in T1 or T2, -1 in T3 or T4, alpha for pump A that stops delivering, and a constant extra outflow
per pair (c12, c34) is kappa = (c12 - c34) / (c12 + c34). With the integration constant z0:

    Z = z0 + alpha Q1 + beta Q2 + kappa S,

least squares over the last WINDOW_S. Before, the fit was Z = alpha Q1 + beta Q2 alone, and the
controller's answer to an outflow it had not been told of went into alpha and beta: T4's outlet
opened from 6.2 to 7.0 mm^2 on a 0.35/0.30 plant "measured" gamma 0.56/0.72 (issue 19; 0.59/0.71 in
config/scenarios/t4-valve-opened.toml). A ramp c t in the fit (an unknown constant outflow per pair,
apart from S) was tried and left out: a pump held at a flow limit integrates to a ramp too, and on
the gamma 0.6/0.6 plant under the LQR (noise 0.5 mm, seed 0) it kept the t statistic below 7.2.
What no window can tell apart is two new unknown flows of opposite split that start in one window
(T2's outlet opened and T4's closed at once).

The determinant of the split, 1 - gamma_a - gamma_b, which carries the sign of the steady-state
gain from (q1, q2) to (h2, h4), is (alpha - beta) / 2. Nothing in it is an estimate of the
controller's: only measured levels (those the estimator was fed), the flows the pumps were given,
and the model's areas.

The check contradicts the model when (alpha - beta) / 2 lies beyond DET_MARGIN on the other side
of 0 from the model's, with a t statistic beyond T_ALARM, for PERSIST_CYCLES cycles in a row.
The t statistic's residual is taken as at least RESIDUAL_FLOOR_M (in level, per tank): on
noise-free readings the residual is the ADC's step, and two nearly constant pump flows would
otherwise give a verdict from nothing.

A window restarts on anything that breaks the balance: a level not measured, a flow not known, a
late cycle, a tank whose level drifts from the physics (flow_mismatch).

Cost: O(1) a cycle. The sums of the fit (means and co-moments of Q1, Q2, S, Z over the window)
are kept as samples come and go; every window they are formed afresh from the stored samples
(numpy, once per WINDOW_S), so rounding cannot build up over a weekend.
"""

from __future__ import annotations

import math
from itertools import chain

import numpy as np

from qtsd.plant.physics import TankParameters

WINDOW_S = 300.0  # the regression's window: a few minutes of plant time
# |t| of (alpha - beta) beyond which its sign is taken as measured. High, because the window's
# residuals are correlated (the integral of a mismatch drifts), which makes the t statistic
# overconfident: over the set it must stay quiet on (tests/safety/test_gain_quiet.py: shipped
# scenarios, outlets +-20 %, leaks, pump failures, biases; MPC and LQR; seeds 0-2) the largest
# against the model's sign was 4.2; on the gamma 0.6/0.6 plant it is 13-50 (seeds 0-4).
T_ALARM = 8.0
DET_MARGIN = 0.1  # and 1 - gamma_a - gamma_b at least this far on the other side of 0
PERSIST_CYCLES = 5  # cycles in a row before the contradiction is raised
# The residual's standard deviation is taken as at least this much water per tank of level:
# 0.1 mm, 0.04 % of a 250 mm span (below a transmitter's accuracy, 0.1 % of span for a good one) and
# 20 steps of the 16-bit input. Without it a noise-free run's verdict rests on the ADC's step alone.
RESIDUAL_FLOOR_M = 1e-4
# The columns of a sample: Q1, Q2, S (the regressors) and Z. Only alpha - beta is judged; kappa is
# a nuisance, and S is all noise when nothing unknown flows: a ridge this small on its diagonal
# keeps the normal equations solvable then, and changes nothing that is identified.
_RIDGE = 1e-9


class PairBalances:
    """The samples of the fit from one cycle's levels and flows: Q1, Q2, S and Z (see above), integrated
    since the last restart. Pure: the caller gives each sample's time."""

    def __init__(self, tanks: TankParameters):
        self._areas = tuple(tanks.tank_areas_m2)
        sqrt_2g = math.sqrt(2.0 * tanks.gravity_m_s2)  # the outflows a sqrt(2 g h) through a2 and a4
        self._a2_sqrt_2g, self._a4_sqrt_2g = tanks.outlet_areas_m2[1] * sqrt_2g, tanks.outlet_areas_m2[3] * sqrt_2g
        self.restart()

    def restart(self) -> None:
        """Integrals from zero again: the next sample is the first."""
        self._started = False
        self._t_s = math.nan  # the last sample's time
        self._outflows = (0.0, 0.0)
        # Since the restart: the pump flows and the outflows through a2 and a4, integrated.
        self._q1 = self._q2 = self._o2 = self._o4 = 0.0

    def sample(self, t_s: float, h1: float, h2: float, h3: float, h4: float, q1: float, q2: float
               ) -> tuple[float, float, float, float]:
        """(Q1, Q2, S, Z) at t_s from finite levels (m, below 0 taken as empty) and the pump flows (m3/s)
        since the sample before."""
        h1, h2, h3, h4 = (h1 if h1 > 0.0 else 0.0, h2 if h2 > 0.0 else 0.0,  # a reading below 0: an empty tank
                          h3 if h3 > 0.0 else 0.0, h4 if h4 > 0.0 else 0.0)
        A1, A2, A3, A4 = self._areas
        out2, out4 = self._a2_sqrt_2g * math.sqrt(h2), self._a4_sqrt_2g * math.sqrt(h4)
        if self._started:
            dt = t_s - self._t_s
            self._q1 += q1 * dt
            self._q2 += q2 * dt
            self._o2 += (out2 + self._outflows[0]) / 2 * dt  # trapezoids
            self._o4 += (out4 + self._outflows[1]) / 2 * dt
        self._started = True
        self._t_s, self._outflows = t_s, (out2, out4)
        pair12 = A1 * h1 + A2 * h2 + self._o2
        pair34 = A3 * h3 + A4 * h4 + self._o4
        return (self._q1, self._q2, pair12 + pair34 - self._q1 - self._q2, pair12 - pair34)


class WindowMoments:
    """Means and co-moments of the last ``window`` samples of (Q1, Q2, S, Z), kept as samples come and go
    (O(1) a sample), and formed afresh from the stored samples once a window so rounding cannot build up."""

    def __init__(self, window: int):
        self.window = window
        self.restart()

    def restart(self) -> None:
        """An empty window."""
        self.n = 0  # samples added since the restart
        self._ring: list[tuple[float, ...]] = []  # the window's samples, a ring: sample k at k % window
        self.mean = [0.0] * 4
        self.co = [[0.0] * 4 for _ in range(4)]  # co-moments, upper triangle: sum of (x - mean)(x - mean)'

    def push(self, x: tuple[float, float, float, float]) -> None:
        """The sample x enters the window's sums; when the window is full, it takes the oldest's place.

        Written out over the 10 entries of the upper triangle: loops cost more than the arithmetic. Each
        entry is the same expression, in the same order, as the loop it replaces (the same floats)."""
        n, w = self.n, self.window
        mean, co = self.mean, self.co
        c0, c1, c2, c3 = co
        slot = n % w
        a0, a1, a2, a3 = x[0] - mean[0], x[1] - mean[1], x[2] - mean[2], x[3] - mean[3]  # from the mean before
        if n >= w:
            # With b = old - mean and d = a - b (= x - old): mean += d / w, C += a a' - b b' - d d' / w.
            old = self._ring[slot]
            b0, b1, b2, b3 = old[0] - mean[0], old[1] - mean[1], old[2] - mean[2], old[3] - mean[3]
            e0, e1, e2, e3 = a0 - b0, a1 - b1, a2 - b2, a3 - b3
            d0, d1, d2, d3 = e0 / w, e1 / w, e2 / w, e3 / w
            mean[0] += d0
            mean[1] += d1
            mean[2] += d2
            mean[3] += d3
            c0[0] += a0 * a0 - b0 * b0 - d0 * e0
            c0[1] += a0 * a1 - b0 * b1 - d0 * e1
            c0[2] += a0 * a2 - b0 * b2 - d0 * e2
            c0[3] += a0 * a3 - b0 * b3 - d0 * e3
            c1[1] += a1 * a1 - b1 * b1 - d1 * e1
            c1[2] += a1 * a2 - b1 * b2 - d1 * e2
            c1[3] += a1 * a3 - b1 * b3 - d1 * e3
            c2[2] += a2 * a2 - b2 * b2 - d2 * e2
            c2[3] += a2 * a3 - b2 * b3 - d2 * e3
            c3[3] += a3 * a3 - b3 * b3 - d3 * e3
            self._ring[slot] = x
        else:
            # One more: mean += a / (n + 1), C += n / (n + 1) a a'.
            f, m = n / (n + 1), n + 1
            mean[0] += a0 / m
            mean[1] += a1 / m
            mean[2] += a2 / m
            mean[3] += a3 / m
            f0, f1, f2, f3 = f * a0, f * a1, f * a2, f * a3
            c0[0] += f0 * a0
            c0[1] += f0 * a1
            c0[2] += f0 * a2
            c0[3] += f0 * a3
            c1[1] += f1 * a1
            c1[2] += f1 * a2
            c1[3] += f1 * a3
            c2[2] += f2 * a2
            c2[3] += f2 * a3
            c3[3] += f3 * a3
            self._ring.append(x)
        self.n = n + 1
        if self.n % w == 0:  # once a window, the sums afresh from the samples: no rounding builds up
            # the window's samples as one array, from a flat iterator: the same array as np.array(self._ring),
            # at half its cost (np.array looks at each of the 75 tuples for its shape and type)
            samples = np.fromiter(chain.from_iterable(self._ring), np.float64, count=4 * w).reshape(w, 4)
            mean_now = samples.mean(axis=0)
            centred = samples - mean_now
            self.mean = mean_now.tolist()
            self.co = (centred.T @ centred).tolist()


class GainSignCheck:
    """The model-validity rule: True once the measured sign of 1 - gamma_a - gamma_b has contradicted
    the model's for PERSIST_CYCLES cycles (see the module's docstring for the fit)."""

    def __init__(self, tanks: TankParameters, period_s: float):
        self.tanks = tanks
        self.model_det = 1.0 - tanks.gamma_a - tanks.gamma_b  # the model's sign of the split
        self.window = max(10, round(WINDOW_S / period_s))
        A1, A2, A3, A4 = tanks.tank_areas_m2
        self._model_sign = math.copysign(1.0, self.model_det)
        self._floor_m3 = RESIDUAL_FLOOR_M * math.sqrt(A1 * A1 + A2 * A2 + A3 * A3 + A4 * A4)
        # The fit's constants, once: the residual's floor squared, and its degrees of freedom (3 regressors and z0)
        self._floor2_m6 = self._floor_m3 ** 2
        self._dof = max(self.window - 4, 1)
        self.last: tuple[float, float, float, float] | None = None  # gamma_a, gamma_b, det, t of the last fit
        self._balances = PairBalances(tanks)
        self._moments = WindowMoments(self.window)
        self._contradicting = 0

    def restart(self) -> None:
        """Anything broke the balance: a new window from the next sample."""
        self._balances.restart()
        self._moments.restart()
        self._contradicting = 0

    def add(self, t_s: float, levels_m, flows_m3s) -> bool:
        """One cycle: the levels measured now (NaN: not measured) and the flows the pumps had since the
        sample before. True when the measured sign has contradicted the model's long enough."""
        h1, h2, h3, h4 = levels_m
        q1, q2 = flows_m3s if flows_m3s is not None else (math.nan, math.nan)
        inf = math.inf  # comparisons written out, not all(map(isfinite, ...)): this runs every cycle
        if not (-inf < h1 < inf and -inf < h2 < inf and -inf < h3 < inf and -inf < h4 < inf
                and -inf < q1 < inf and -inf < q2 < inf):
            self.restart()
            return False
        moments = self._moments
        moments.push(self._balances.sample(t_s, h1, h2, h3, h4, q1, q2))
        if moments.n < self.window:
            return False
        self.last = self._fit()
        _, _, det, t = self.last
        wrong_sign = det * self._model_sign < -DET_MARGIN and abs(t) > T_ALARM
        self._contradicting = self._contradicting + 1 if wrong_sign else 0
        return self._contradicting >= PERSIST_CYCLES

    def _fit(self) -> tuple[float, float, float, float]:
        """The centred normal equations C theta = c (C of Q1, Q2, S; c against Z), by Cholesky, written
        out for 3 x 3: numpy's calls would cost more than the arithmetic."""
        (a00, a01, a02, b0), (_, a11, a12, b1), (_, _, a22, b2), (_, _, _, zz) = self._moments.co
        # max() written out as the comparisons it makes (the first of the largest; NaN stays NaN)
        largest = a11 if a11 > a00 else a00
        a22 += _RIDGE * (1e-300 if 1e-300 > largest else largest)
        if a00 <= 0.0:
            return _NO_VERDICT
        l00 = math.sqrt(a00)
        l10, l20 = a01 / l00, a02 / l00
        d11 = a11 - l10 * l10
        if d11 <= 1e-12 * a11:
            return _NO_VERDICT  # the two pumps did not move apart: no verdict
        l11 = math.sqrt(d11)
        l21 = (a12 - l20 * l10) / l11
        d22 = a22 - l20 * l20 - l21 * l21
        if d22 <= 0.0:
            return _NO_VERDICT
        l22 = math.sqrt(d22)
        y0 = b0 / l00  # L y = c
        y1 = (b1 - l10 * y0) / l11
        y2 = (b2 - l20 * y0 - l21 * y1) / l22
        kappa = y2 / l22  # L' theta = y
        beta = (y1 - l21 * kappa) / l11
        alpha = (y0 - l10 * beta - l20 * kappa) / l00
        rss = zz - (y0 * y0 + y1 * y1 + y2 * y2)  # z'z - c' C^-1 c
        s2 = rss / self._dof
        if self._floor2_m6 > s2:  # max(s2, the floor's), as max() takes them
            s2 = self._floor2_m6
        u0 = 1.0 / l00  # var(alpha - beta) = s2 |L^-1 v|^2, v = (1, -1, 0)
        u1 = (-1.0 - l10 * u0) / l11
        u2 = (-l20 * u0 - l21 * u1) / l22
        var = s2 * (u0 * u0 + u1 * u1 + u2 * u2)
        se = math.sqrt(1e-300 if 1e-300 > var else var)
        return (1.0 - alpha) / 2.0, (1.0 + beta) / 2.0, (alpha - beta) / 2.0, (alpha - beta) / se


_NO_VERDICT = (math.nan, math.nan, math.nan, 0.0)
