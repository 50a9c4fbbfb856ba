"""Steady-state target (17), and a constrained least-squares target when (17) breaks a limit.

(17) is square here (4 + 2 rows and columns): [A - I, B; H C, 0] [x; u] =
[-B_d d; r]. When its solution needs a flow outside the pump limits or a level
outside the level limits (an unreachable setpoint, a large mismatch, a leak),
the target becomes the steady state of the model that gets h2, h4 as close to
r as the limits allow: flows hard, levels soft with an exact penalty, so the
problem always has a solution. The result says whether it was clipped.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import piqp

from .model import LinearModel

# A target within this much (internal units: mm, ml/s) of a limit counts as inside.
LIMIT_TOLERANCE = 1e-9
LEVEL_SLACK_PENALTY = 1e4  # per mm of steady-state level violation; dwarfs any tracking gradient


@dataclass(frozen=True)
class Target:
    x: np.ndarray  # scaled deviation from h0
    u: np.ndarray  # scaled deviation from q0
    clipped: bool


class TargetCalculator:
    def __init__(self, model: LinearModel, tracking_weight: np.ndarray):
        self.model = model
        n = 4
        A, B = model.A, model.B
        square = np.block([[A - np.eye(n), B], [model.H @ model.C, np.zeros((2, 2))]])
        self._square_inv = np.linalg.inv(square)
        # Steady state as a function of the flows alone: x = G u + g(d).
        self._steady_inv = np.linalg.inv(np.eye(n) - A)
        self._G = self._steady_inv @ B
        self._tracking_weight = np.asarray(tracking_weight)  # on (h2, h4) errors
        self._solver = None

    def exact(self, d_hat: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        sol = self._square_inv @ np.concatenate([-self.model.Bd @ d_hat, r])
        return sol[:4], sol[4:]

    def _within_limits(self, x, u) -> bool:
        m = self.model
        tol = LIMIT_TOLERANCE
        return bool(
            np.all(u >= m.u_min - tol) and np.all(u <= m.u_max + tol)
            and np.all(x >= m.x_min - tol) and np.all(x <= m.x_max + tol)
        )

    def compute(self, d_hat: np.ndarray, r: np.ndarray) -> Target:
        x, u = self.exact(d_hat, r)
        if self._within_limits(x, u):
            return Target(x=x, u=u, clipped=False)
        return self._constrained(d_hat, r)

    def _constrained(self, d_hat: np.ndarray, r: np.ndarray) -> Target:
        """min ||H x - r||_W^2 + rho * sum(s)  s.t.  x = G u + g, u in limits, x_min - s <= x <= x_max + s."""
        m = self.model
        g = self._steady_inv @ (m.Bd @ d_hat)
        HG = m.H @ self._G
        W = np.diag(self._tracking_weight)
        # variables: u (2), s (4); a tiny quadratic on s keeps the Hessian definite
        P = np.zeros((6, 6))
        P[:2, :2] = 2 * HG.T @ W @ HG + 1e-9 * np.eye(2)
        P[2:, 2:] = 1e-6 * np.eye(4)
        c = np.concatenate([2 * HG.T @ W @ (m.H @ g - r), np.full(4, LEVEL_SLACK_PENALTY)])
        Gm = np.zeros((8, 6))
        Gm[:4, :2] = self._G
        Gm[:4, 2:] = np.eye(4)  # G u + s >= x_min - g
        Gm[4:, :2] = self._G
        Gm[4:, 2:] = -np.eye(4)  # G u - s <= x_max - g
        h_l = np.concatenate([m.x_min - g, np.full(4, -np.inf)])
        h_u = np.concatenate([np.full(4, np.inf), m.x_max - g])
        x_l = np.concatenate([m.u_min, np.zeros(4)])
        x_u = np.concatenate([m.u_max, np.full(4, np.inf)])
        if self._solver is None:
            self._solver = piqp.DenseSolver()
            self._solver.settings.verbose = False
            self._solver.setup(np.asfortranarray(P), c, None, None, np.asfortranarray(Gm), h_l, h_u, x_l, x_u)
        else:
            self._solver.update(c=c, h_l=h_l, h_u=h_u)  # P, G and the flow bounds never change
        status = self._solver.solve()
        if status == piqp.PIQP_SOLVED:
            u = np.clip(self._solver.result.x[:2], m.u_min, m.u_max)
        else:
            # Cannot happen for a convex box-constrained problem, but never pass garbage on:
            # hold the flows of the exact target, clipped to the pump limits.
            u = np.clip(self.exact(d_hat, r)[1], m.u_min, m.u_max)
        return Target(x=self._G @ u + g, u=u, clipped=True)
