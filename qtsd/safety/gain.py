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
from collections import deque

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
        self._samples: deque = deque(maxlen=self.window + 1)  # (t_s, water T1+T2, water T3+T4, out2, out4, q)
        self._contradicting = 0
        self.last: tuple[float, float, float, float] | None = None  # gamma_a, gamma_b, det, t of the last fit

    def restart(self) -> None:
        self._samples.clear()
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
        sample = (t_s, A1 * h1 + A2 * h2, A3 * h3 + A4 * h4, p.outlet_areas_m2[1] * math.sqrt(two_g * h2),
                  p.outlet_areas_m2[3] * math.sqrt(two_g * h4), (float(flows_m3s[0]), float(flows_m3s[1])))
        self._samples.append(sample)
        if len(self._samples) <= self.window:
            return False
        self.last = self._fit()
        _, _, det, t = self.last
        wrong_sign = det * math.copysign(1.0, self.model_det) < -DET_MARGIN and abs(t) > T_ALARM
        self._contradicting = self._contradicting + 1 if wrong_sign else 0
        return self._contradicting >= PERSIST_CYCLES

    def _fit(self) -> tuple[float, float, float, float]:
        samples = list(self._samples)
        s = np.array([x[:5] for x in samples])
        q = np.array([x[5] for x in samples[1:]])  # the flows held over each period
        dt = np.diff(s[:, 0])
        # Integrated from the window's first sample: trapezoids for the outflows.
        out = np.vstack([np.zeros(2), np.cumsum((s[1:, 3:5] + s[:-1, 3:5]) / 2 * dt[:, None], axis=0)])
        Q = np.vstack([np.zeros(2), np.cumsum(q * dt[:, None], axis=0)])
        Z = (s[:, 1] - s[0, 1] + out[:, 0]) - (s[:, 2] - s[0, 2] + out[:, 1])
        XtX = Q.T @ Q
        if abs(np.linalg.det(XtX)) <= 1e-12 * max(np.trace(XtX) ** 2, 1e-300):
            return math.nan, math.nan, math.nan, 0.0  # the two pumps did not move apart: no verdict
        inv = np.linalg.inv(XtX)
        alpha, beta = inv @ (Q.T @ Z)
        residual = Z - Q @ np.array([alpha, beta])
        s2 = float(residual @ residual) / max(len(Z) - 2, 1)
        c = np.array([1.0, -1.0])
        se = math.sqrt(max(s2 * float(c @ inv @ c), 1e-300))
        det = (alpha - beta) / 2.0
        return (1.0 - alpha) / 2.0, (1.0 + beta) / 2.0, det, (alpha - beta) / se
