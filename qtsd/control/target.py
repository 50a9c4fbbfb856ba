"""Steady-state target (17), and a constrained least-squares target when (17) breaks a limit.

(17) is square here (4 + 2 rows and columns): [A - I, B; H C, 0] [x; u] =
[-B_d d; r - H C_d d], with the configured disturbance model's B_d and C_d
(an output disturbance moves the level the target must put at r, and the
level limits apply to the level C x + C_d d, not to the state). When its solution needs a flow outside the pump limits or a level
outside the level limits (an unreachable setpoint, a large mismatch, a leak),
the target becomes the steady state of the model that gets h2, h4 as close to
r as the limits allow: flows hard, levels soft with an exact penalty, so the
problem always has a solution. The result says whether it was clipped.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import piqp

from qtsd.control.model import LinearModel, all_true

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
        square_inv = np.linalg.inv(square)
        # [x; u] = square_inv [-B_d d; r - H C_d d], split once so a cycle does two small products.
        self._from_d = -square_inv[:, :n] @ model.Bd - square_inv[:, n:] @ model.H @ model.Cd
        self._from_r = square_inv[:, n:]
        self._Cd = model.Cd
        self._output_disturbance = bool(np.any(model.Cd))
        # The limits of [x; u] as one vector each, widened by the tolerance.
        self._lower = np.concatenate([model.x_min, model.u_min]) - LIMIT_TOLERANCE
        self._upper = np.concatenate([model.x_max, model.u_max]) + LIMIT_TOLERANCE
        # Steady state as a function of the flows alone: x = G u + g(d).
        self._steady_inv = np.linalg.inv(np.eye(n) - A)
        self._G = self._steady_inv @ B
        self._tracking_weight = np.asarray(tracking_weight)  # on (h2, h4) errors
        # The constrained problem's Hessian, G and flow bounds never change: set up at start
        # and again by reset(), updated in between (see MpcQp.reset for why).
        HG = model.H @ self._G
        self._HGW = HG.T @ np.diag(self._tracking_weight)
        P = np.zeros((6, 6))
        P[:2, :2] = 2 * self._HGW @ HG + 1e-9 * np.eye(2)
        P[2:, 2:] = 1e-6 * np.eye(4)
        Gm = np.zeros((8, 6))
        Gm[:4, :2] = self._G
        Gm[:4, 2:] = np.eye(4)  # G u + s >= x_min - g
        Gm[4:, :2] = self._G
        Gm[4:, 2:] = -np.eye(4)  # G u - s <= x_max - g
        self._problem = (np.asfortranarray(P), np.asfortranarray(Gm),
                         np.concatenate([model.u_min, np.zeros(4)]), np.concatenate([model.u_max, np.full(4, np.inf)]))
        self.reset()

    def reset(self) -> None:
        """A new PIQP solver for the constrained target, set up with neutral vectors."""
        P, Gm, x_l, x_u = self._problem
        self._solver = piqp.DenseSolver()
        self._solver.settings.verbose = False
        c, h_l, h_u = self._vectors(np.zeros(self.model.n_disturbances), np.zeros(2))
        self._solver.setup(P, c, None, None, Gm, h_l, h_u, x_l, x_u)

    def exact(self, d_hat: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        sol = self._from_d @ d_hat + self._from_r @ r
        return sol[:4], sol[4:]

    def compute(self, d_hat: np.ndarray, r: np.ndarray) -> Target:
        sol = self._from_d @ d_hat + self._from_r @ r
        # The limits are on the levels: C x + C_d d.
        levels = np.concatenate([sol[:4] + self._Cd @ d_hat, sol[4:]]) if self._output_disturbance else sol
        # NaN compares False, so a non-finite target goes to the constrained problem too.
        if all_true((levels >= self._lower) & (levels <= self._upper)):
            return Target(x=sol[:4], u=sol[4:], clipped=False)
        return self._constrained(d_hat, r)

    def _vectors(self, d_hat: np.ndarray, r: np.ndarray):
        m = self.model
        # g: the steady state of the disturbance alone, as the levels see it (C_d d added).
        g = self._steady_inv @ (m.Bd @ d_hat) + m.Cd @ d_hat
        c = np.concatenate([2 * self._HGW @ (m.H @ g - r), np.full(4, LEVEL_SLACK_PENALTY)])
        h_l = np.concatenate([m.x_min - g, np.full(4, -np.inf)])
        h_u = np.concatenate([np.full(4, np.inf), m.x_max - g])
        return c, h_l, h_u

    def _constrained(self, d_hat: np.ndarray, r: np.ndarray) -> Target:
        """min ||H y - r||_W^2 + rho * sum(s)  s.t.  y = G u + g, u in limits, x_min - s <= y <= x_max + s
        (y = x + C_d d: the levels)."""
        m = self.model
        # variables: u (2), s (4); a tiny quadratic on s keeps the Hessian definite
        c, h_l, h_u = self._vectors(d_hat, r)
        self._solver.update(c=c, h_l=h_l, h_u=h_u)
        status = self._solver.solve()
        if status == piqp.PIQP_SOLVED:
            u = np.clip(self._solver.result.x[:2], m.u_min, m.u_max)
        else:
            # Cannot happen for a convex box-constrained problem, but never pass garbage on:
            # hold the flows of the exact target, clipped to the pump limits.
            u = np.clip(self.exact(d_hat, r)[1], m.u_min, m.u_max)
        g = self._steady_inv @ (m.Bd @ d_hat)
        return Target(x=self._G @ u + g, u=u, clipped=True)
