"""Steady-state target (17), and a constrained least-squares target when (17) breaks a limit.

(17) is square here (4 + 2 rows and columns): [A - I, B; H C, 0] [x; u] =
[-B_d d; r - H C_d d], with the configured disturbance model's B_d and C_d
(an output disturbance moves the level the target must put at r, and the
level limits apply to the level C x + C_d d, not to the state). When its solution needs a flow outside the pump limits or a level
outside the level limits (an unreachable setpoint, a large mismatch, a leak),
the target becomes the steady state of the model that gets h2, h4 as close to
r as the limits allow: flows hard, levels soft with an exact penalty, so the
problem always has a solution. The result says whether it was clipped.

With a priority (``controller.target_priority``, e.g. h2 before h4) the
constrained target is lexicographic: first the steady state that brings the
first output as close to its setpoint as the limits allow, then, with that
output held there by an equality, the one closest for the other. Without one,
the two errors are traded by the tracking weights. The result names the
outputs that gave way (a target more than GAVE_WAY_MM from the setpoint).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import piqp

from qtsd.control.model import LinearModel, all_true

# A target within this much (internal units: mm, ml/s) of a limit counts as inside.
LIMIT_TOLERANCE = 1e-9
LEVEL_SLACK_PENALTY = 1e4  # per mm of steady-state level violation; dwarfs any tracking gradient
GAVE_WAY_MM = 1e-3  # a controlled output whose target is further than this from its setpoint gave way
OUTPUTS = ("h2", "h4")  # the controlled outputs, in the order of H


@dataclass(frozen=True)
class Target:
    """A steady-state target (x, u) and whether the limits clipped it."""
    x: np.ndarray  # scaled deviation from h0
    u: np.ndarray  # scaled deviation from q0
    clipped: bool
    gave_way: tuple[str, ...] = ()  # the controlled outputs (OUTPUTS) whose target is not their setpoint


class TargetCalculator:
    """(17), or the constrained least-squares target when (17) leaves a limit; set up once per model."""

    def __init__(self, model: LinearModel, tracking_weight: np.ndarray, priority: tuple[str, ...] = ()):
        """``priority``: output names (OUTPUTS), most important first; () trades them by weight."""
        self.model = model
        self._first = OUTPUTS.index(priority[0]) if priority else None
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
        self._HG = HG = model.H @ self._G
        Gm = np.zeros((8, 6))
        Gm[:4, :2] = self._G
        Gm[:4, 2:] = np.eye(4)  # G u + s >= x_min - g
        Gm[4:, :2] = self._G
        Gm[4:, 2:] = -np.eye(4)  # G u - s <= x_max - g
        self._Gm = np.asfortranarray(Gm)
        self._bounds = (np.concatenate([model.u_min, np.zeros(4)]), np.concatenate([model.u_max, np.full(4, np.inf)]))
        self._stages: tuple
        if self._first is None:
            self._stages = (self._stage(self._tracking_weight),)
        else:  # lexicographic: the first output alone, then the other with the first held by an equality
            alone = np.zeros(2)
            alone[self._first] = self._tracking_weight[self._first]
            other = self._tracking_weight - alone
            held = np.zeros((1, 6))
            held[0, :2] = HG[self._first]
            self._stages = (self._stage(alone), self._stage(other, held))
        self.reset()

    def _stage(self, weight: np.ndarray, equality: np.ndarray | None = None):
        """One least-squares problem over [u; s]: its P, the linear term per (H g - r), and an equality row."""
        HGW = self._HG.T @ np.diag(weight)
        P = np.zeros((6, 6))
        P[:2, :2] = 2 * HGW @ self._HG + 1e-9 * np.eye(2)
        P[2:, 2:] = 1e-6 * np.eye(4)
        return np.asfortranarray(P), HGW, equality

    def reset(self) -> None:
        """New PIQP solvers for the constrained target, set up with neutral vectors."""
        self._solvers = []
        x_l, x_u = self._bounds
        zero_d = np.zeros(self.model.n_disturbances)
        for P, HGW, equality in self._stages:
            solver = piqp.DenseSolver()
            solver.settings.verbose = False
            c, h_l, h_u = self._vectors(zero_d, np.zeros(2), HGW)
            b = None if equality is None else np.zeros(1)
            solver.setup(P, c, None if equality is None else np.asfortranarray(equality), b,
                         self._Gm, h_l, h_u, x_l, x_u)
            self._solvers.append(solver)

    @property
    def per_disturbance(self) -> np.ndarray:
        """[x; u] of (17) per unit d_hat with r = 0 (6 x n_d): the target's part that moves with d."""
        return self._from_d

    def exact(self, d_hat: np.ndarray, r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(17) solved: the steady state (x, u) for d_hat and r, limits not considered."""
        sol = self._from_d @ d_hat + self._from_r @ r
        return sol[:4], sol[4:]

    def compute(self, d_hat: np.ndarray, r: np.ndarray) -> Target:
        """The target for d_hat and r: (17) when it keeps every limit, else the constrained one."""
        sol = self._from_d @ d_hat + self._from_r @ r
        # The limits are on the levels: C x + C_d d.
        levels = np.concatenate([sol[:4] + self._Cd @ d_hat, sol[4:]]) if self._output_disturbance else sol
        # NaN compares False, so a non-finite target goes to the constrained problem too.
        if all_true((levels >= self._lower) & (levels <= self._upper)):
            return Target(x=sol[:4], u=sol[4:], clipped=False)
        return self._constrained(d_hat, r)

    def _vectors(self, d_hat: np.ndarray, r: np.ndarray, HGW: np.ndarray):
        m = self.model
        # g: the steady state of the disturbance alone, as the levels see it (C_d d added).
        g = self._steady_inv @ (m.Bd @ d_hat) + m.Cd @ d_hat
        c = np.concatenate([2 * HGW @ (m.H @ g - r), np.full(4, LEVEL_SLACK_PENALTY)])
        h_l = np.concatenate([m.x_min - g, np.full(4, -np.inf)])
        h_u = np.concatenate([np.full(4, np.inf), m.x_max - g])
        return c, h_l, h_u

    def _constrained(self, d_hat: np.ndarray, r: np.ndarray) -> Target:
        """min ||H y - r||_W^2 + rho * sum(s)  s.t.  y = G u + g, u in limits, x_min - s <= y <= x_max + s
        (y = x + C_d d: the levels).

        With a priority, two such problems: W on the first output alone, then W on the other
        with the first output's steady state held where the first problem put it.
        """
        m = self.model
        # variables: u (2), s (4); a tiny quadratic on s keeps the Hessian definite
        g = self._steady_inv @ (m.Bd @ d_hat)  # the states' part; the levels add C_d d
        u = None
        for (_, HGW, equality), solver in zip(self._stages, self._solvers):
            c, h_l, h_u = self._vectors(d_hat, r, HGW)
            if equality is None:
                solver.update(c=c, h_l=h_l, h_u=h_u)
            else:  # the first output held at what the first stage reached: HG u = H x - H g
                solver.update(c=c, h_l=h_l, h_u=h_u, b=np.array([self._HG[self._first] @ u]))
            if solver.solve() != piqp.PIQP_SOLVED:
                u = None
                break
            u = np.clip(solver.result.x[:2], m.u_min, m.u_max)
        if u is None:
            # Cannot happen for a convex box-constrained problem, but never pass garbage on:
            # hold the flows of the exact target, clipped to the pump limits.
            u = np.clip(self.exact(d_hat, r)[1], m.u_min, m.u_max)
        x = self._G @ u + g
        miss = np.abs(m.H @ (x + m.Cd @ d_hat) - r) > GAVE_WAY_MM  # on the levels, C_d d included
        return Target(x=x, u=u, clipped=True, gave_way=tuple(name for name, off in zip(OUTPUTS, miss) if off))
