"""The model-validity check: does the measured response have the sign of the model's steady-state gain?

Pure: no I/O, no clock. Eq. (1) summed over each coupled pair cancels the flow through the
wall, so the water of T1+T2 and of T3+T4 obeys, with the outflows through a2 and a4 from the
measured h2 and h4 (ERRATA.md, eq. (5) and its inverse):

    d/dt (A1 h1 + A2 h2) + a2 sqrt(2 g h2) = (1 - gamma_a) q1 + gamma_b q2
    d/dt (A3 h3 + A4 h4) + a4 sqrt(2 g h4) = gamma_a q1 + (1 - gamma_b) q2

Their difference, integrated over a window (the integral method: the levels' noise stays white,
where a difference quotient would amplify it), is a regression without intercept on the
integrated pump flows:  Z(t) = alpha Q1(t) + beta Q2(t),  alpha = 1 - 2 gamma_a,
beta = 2 gamma_b - 1. The determinant of the split, 1 - gamma_a - gamma_b, which carries the
sign of the steady-state gain from (q1, q2) to (h2, h4), is (alpha - beta) / 2. Nothing in it is
an estimate of the controller's: only measured levels (those the estimator was fed), the flows the
pumps were given, and the model's areas.

The check contradicts the model when (alpha - beta) / 2 lies beyond DET_MARGIN on the other side
of 0 from the model's, with a t statistic beyond T_ALARM on the regression's own residual, for
PERSIST_CYCLES cycles in a row.
A window restarts on anything that breaks the balance: a level not measured, a flow not known, a
late cycle, a tank whose level drifts from the physics (a leak, a valve, a pump: flow_mismatch).
"""

from __future__ import annotations

import math

import numpy as np

from qtsd.plant.physics import TankParameters

WINDOW_S = 300.0  # the regression's window: a few minutes of plant time
# |t| of (alpha - beta) beyond which its sign is taken as measured. High, because the window's
# residuals are correlated (the integral of a mismatch drifts), which makes the t statistic
# overconfident: on the 7 shipped scenarios, 8 noise seeds each, it reached 4.8 with the model's sign
# right and the pumps on a limit; on the gamma 0.6/0.6 plant it is 13-31.
T_ALARM = 10.0
DET_MARGIN = 0.1  # and 1 - gamma_a - gamma_b at least this far on the other side of 0
PERSIST_CYCLES = 5  # cycles in a row before the contradiction is raised


class GainSignCheck:
    def __init__(self, tanks: TankParameters, period_s: float):
        self.tanks = tanks
        self.model_det = 1.0 - tanks.gamma_a - tanks.gamma_b  # the model's sign of the split
        self.window = max(10, round(WINDOW_S / period_s))
        # The window's samples, oldest first, a row each: t_s, water T1+T2, water T3+T4, and since the row
        # before: the outflows through a2 and a4 (trapezoids) and the pump flows, integrated over the period.
        # A numpy array shifted in place, the integrals formed as the samples come: the fit runs every
        # cycle, and from Python tuples it cost more than the rest of the safety layer.
        self._samples = np.zeros((self.window + 1, 7))
        self._outflows = (0.0, 0.0)  # the last sample's outflows through a2 and a4
        self._count = 0
        self._contradicting = 0
        self.last: tuple[float, float, float, float] | None = None  # gamma_a, gamma_b, det, t of the last fit

    def restart(self) -> None:
        self._count = 0
        self._contradicting = 0

    def add(self, t_s: float, levels_m, flows_m3s) -> bool:
        """One cycle: the levels measured now (NaN: not measured) and the flows the pumps had since the
        sample before. True when the measured sign has contradicted the model's long enough."""
        p = self.tanks
        if not all(map(math.isfinite, levels_m)) or flows_m3s is None or not all(map(math.isfinite, flows_m3s)):
            self.restart()
            return False
        A1, A2, A3, A4 = p.tank_areas_m2
        h1, h2, h3, h4 = (max(float(h), 0.0) for h in levels_m)
        two_g = 2.0 * p.gravity_m_s2
        out2, out4 = p.outlet_areas_m2[1] * math.sqrt(two_g * h2), p.outlet_areas_m2[3] * math.sqrt(two_g * h4)
        if self._count:
            dt = t_s - self._samples[self._count - 1, 0]
            steps = ((out2 + self._outflows[0]) / 2 * dt, (out4 + self._outflows[1]) / 2 * dt,
                     float(flows_m3s[0]) * dt, float(flows_m3s[1]) * dt)
        else:
            steps = (0.0, 0.0, 0.0, 0.0)
        self._outflows = (out2, out4)
        sample = (t_s, A1 * h1 + A2 * h2, A3 * h3 + A4 * h4, *steps)
        if self._count == len(self._samples):
            self._samples[:-1] = self._samples[1:]  # the oldest sample leaves the window
            self._samples[-1] = sample
        else:
            self._samples[self._count] = sample
            self._count += 1
        if self._count <= self.window:
            return False
        self.last = self._fit()
        _, _, det, t = self.last
        wrong_sign = det * math.copysign(1.0, self.model_det) < -DET_MARGIN and abs(t) > T_ALARM
        self._contradicting = self._contradicting + 1 if wrong_sign else 0
        return self._contradicting >= PERSIST_CYCLES

    def _fit(self) -> tuple[float, float, float, float]:
        s = self._samples
        # Integrated from the window's first sample (its own row's increments reach back before it).
        integrals = np.cumsum(s[1:, 3:7], axis=0)  # outflow a2, outflow a4, pump A, pump B
        Z = (s[1:, 1] - s[0, 1] + integrals[:, 0]) - (s[1:, 2] - s[0, 2] + integrals[:, 1])
        Q = integrals[:, 2:4]
        (a, b), (_, c) = (Q.T @ Q).tolist()  # the first sample's row would add zeros: left out
        y1, y2 = (Q.T @ Z).tolist()
        det_xtx = a * c - b * b
        if abs(det_xtx) <= 1e-12 * max((a + c) ** 2, 1e-300):
            return math.nan, math.nan, math.nan, 0.0  # the two pumps did not move apart: no verdict
        alpha, beta = (c * y1 - b * y2) / det_xtx, (a * y2 - b * y1) / det_xtx
        residual = Z - Q @ np.array([alpha, beta])
        s2 = float(residual @ residual) / max(len(Z) + 1 - 2, 1)  # n = the window's samples, the first included
        # var(alpha - beta) = s2 c' (X'X)^-1 c with c = (1, -1): (X'X)^-1 = [[c, -b], [-b, a]] / det
        se = math.sqrt(max(s2 * (c + a + 2 * b) / det_xtx, 1e-300))
        det = (alpha - beta) / 2.0
        return (1.0 - alpha) / 2.0, (1.0 + beta) / 2.0, det, (alpha - beta) / se
