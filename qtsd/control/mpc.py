"""The MPC of (19)-(20) as one condensed QP, built once and updated each cycle (PIQP).

Decision variables, in internal units (mm, ml/s):
    V = [dv_0 .. dv_{Nc-1}]   free moves relative to the target input over the
                              control horizon Nc; the input is held at dv_{Nc-1}
                              from step Nc to the end of the prediction horizon N
                              (dU = T V). Nc = 8 of N = 30 (the defaults) keeps the QP small
                              enough for a sub-millisecond solve; the plant's
                              time constants (30-80 s, 8-20 periods) gain little
                              from later free moves.
    s_lo, s_hi (4 each)       worst violation of each tank's lower/upper level
                              limit over the horizon (exact-penalty slacks)
Cost: sum ||dx_i||_Q + ||du_i||_R + ||u_i - u_{i-1}||_S over the horizon,
||dx_N||_P with P from the discrete Riccati equation, rho * sum(s) + small s^2.
Flow limits are hard bounds on dU; level limits are soft, so the QP is
feasible whatever the measurement says. Only c, the constraint bounds and the
variable bounds change between cycles: the Hessian and G are fixed at setup.

Most cycles no limit is active (at a setpoint, always; in the Table II run
322 of 375 cycles). Then the unconstrained optimum V = -H^-1 c with zero
slacks meets every limit, and a point that is optimal without the limits
and satisfies them is the QP's solution (KKT with all multipliers zero but
the slacks' bounds). solve() checks that first, in two small products, and
calls PIQP only when some limit would be broken; status UNCONSTRAINED says
which way a cycle went. It is the same QP's exact solution; PIQP's agrees
with it to ~1e-6 ml/s (in the Table II run the flows moved by at most
1.4e-8 ml/s against PIQP in every cycle), and it saves ~0.35 ms a cycle.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import piqp
from scipy.linalg import block_diag, solve_discrete_are

from qtsd.control.model import LinearModel, all_true

SLACK_QUADRATIC = 1.0  # per mm^2, only to make the Hessian definite in s
UNCONSTRAINED = "UNCONSTRAINED"  # qp_status when no limit was active and PIQP was not needed


@dataclass(frozen=True)
class MpcWeights:
    Q: np.ndarray  # 4x4 per mm^2
    R: np.ndarray  # 2x2 per (ml/s)^2
    S: np.ndarray  # 2x2 per (ml/s)^2 of change between cycles
    slack_linear: float  # per mm


@dataclass(frozen=True)
class QpSolution:
    status: str  # PIQP's status name, e.g. "PIQP_SOLVED", or UNCONSTRAINED
    solved: bool
    iterations: int
    solve_time_s: float  # as measured by PIQP itself; 0 when PIQP was not called
    du: np.ndarray | None  # N x 2 planned moves relative to the target (None when not solved)
    slack: np.ndarray | None


def terminal_weight(A, B, Q, R) -> np.ndarray:
    return solve_discrete_are(A, B, Q, R)


class MpcQp:
    def __init__(self, model: LinearModel, horizon: int, control_horizon: int, weights: MpcWeights,
                 max_iter: int = 100, terminal_P: np.ndarray | None = None):
        """``terminal_P``: the terminal weight when the caller has solved its Riccati equation
        (the successive linearisation, qtsd.control.riccati); None: solved here."""
        A, B = model.A, model.B
        n, m, N = 4, 2, horizon
        Nc = min(control_horizon, horizon)
        self.model, self.N, self.Nc = model, N, Nc
        # Blocking: step i uses free move min(i, Nc - 1).
        T = np.zeros((m * N, m * Nc))
        for i in range(N):
            j = min(i, Nc - 1)
            T[m * i:m * (i + 1), m * j:m * (j + 1)] = np.eye(m)
        self.T = T
        P = terminal_weight(A, B, weights.Q, weights.R) if terminal_P is None else terminal_P
        # Predictions dx_1..dx_N = Phi dx_0 + Gamma dU; block (i, j) of Gamma is A^(i-j) B for j <= i.
        powers = np.empty((N + 1, n, n))
        powers[0] = np.eye(n)
        for k in range(N):
            powers[k + 1] = A @ powers[k]
        self.Phi = powers[1:].reshape(n * N, n)
        rows, cols = np.tril_indices(N)
        blocks = np.zeros((N, N, n, m))
        blocks[rows, cols] = powers[rows - cols] @ B
        Gamma = blocks.transpose(0, 2, 1, 3).reshape(n * N, m * N)
        GammaT = Gamma @ T
        Qbar = np.kron(np.eye(N), weights.Q)
        Qbar[-n:, -n:] = P
        Rbar = np.kron(np.eye(N), weights.R)
        Sbar = np.kron(np.eye(N), weights.S)
        D = np.eye(m * N) - np.eye(m * N, k=-m)  # Delta u_i = du_i - du_{i-1}
        Huu = T.T @ (Gamma.T @ Qbar @ Gamma + Rbar + D.T @ Sbar @ D) @ T
        # PIQP's c (twice the cost's linear term, see Hq) per unit dx_0 and per unit u_prev - u_target
        self._c_per_x0 = 2 * GammaT.T @ Qbar @ self.Phi
        self._c_per_e0 = -2 * T.T @ D.T @ Sbar[:, :m]
        nu, ns = m * Nc, 8
        # PIQP minimises 1/2 z'Pz + c'z: P is twice the Hessian of the cost above.
        self.Hq = 2 * block_diag(Huu, SLACK_QUADRATIC * np.eye(ns))
        self._c_slack = np.full(ns, weights.slack_linear)
        # Level limits are checked at every step while moves are free, then at
        # every second step: the held input gives a smooth approach there, and
        # the QP's cost grows with the number of rows far more than with its
        # variables (measured with PIQP: 240 rows 0.42 ms, 120 rows 0.25 ms).
        steps = sorted(set(range(Nc)) | set(range(Nc + 1, N, 2)) | {N - 1})
        self.checked_steps = [k + 1 for k in steps]
        rows_idx = np.concatenate([np.arange(n * k, n * (k + 1)) for k in steps])
        GammaC, PhiC = GammaT[rows_idx], self.Phi[rows_idx]
        nr = len(rows_idx)
        E = np.tile(np.eye(n), (len(steps), 1))
        G = np.zeros((2 * nr, nu + ns))
        G[:nr, :nu] = GammaC
        G[:nr, nu:nu + 4] = E  # Gamma T V + s_lo >= lo
        G[nr:, :nu] = GammaC
        G[nr:, nu + 4:] = -E  # Gamma T V - s_hi <= hi
        self._PhiC = PhiC
        self.G = G
        # For the unconstrained optimum of the moves (PIQP's c is the linear term of 1/2 z'Hq z).
        self._unconstrained_per_c = -np.linalg.inv(self.Hq[:nu, :nu])
        self._GammaC = GammaC
        self._c = np.concatenate([np.zeros(nu), self._c_slack])
        self._h_l = np.full(2 * nr, -np.inf)
        self._h_u = np.full(2 * nr, np.inf)
        self._x_l = np.zeros(nu + ns)
        self._x_u = np.full(nu + ns, np.inf)
        # Views into the buffers above, one row per checked step (levels) or free move (flows),
        # so that a cycle fills them by broadcasting instead of np.tile.
        self._level_lo = self._h_l[:nr].reshape(len(steps), n)
        self._level_hi = self._h_u[nr:].reshape(len(steps), n)
        self._flow_lo = self._x_l[:nu].reshape(Nc, m)
        self._flow_hi = self._x_u[:nu].reshape(Nc, m)
        self.terminal_P = P
        self.weights = weights
        self._max_iter = max_iter
        self.reset()

    def reset(self) -> None:
        """A new PIQP solver, set up with neutral vectors; every cycle after it only updates.

        PIQP's answer depends in its last bits on what the solver solved before (measured:
        the same QP solved twice in a row differs by ~4e-16). A fresh solver after each
        reset makes a controller's flows depend only on its inputs since start or reset,
        so a replay from either point reproduces them bit for bit.
        """
        n, m = 4, 2
        self._solver = piqp.DenseSolver()
        s = self._solver.settings
        s.verbose = False
        s.max_iter = self._max_iter
        s.compute_timings = True
        c, h_l, h_u, x_l, x_u = self._vectors(np.zeros(n), np.zeros(n), np.zeros(m), np.zeros(m))
        self._solver.setup(np.asfortranarray(self.Hq), c, None, None, np.asfortranarray(self.G), h_l, h_u, x_l, x_u)
        # PIQP's duality-gap test stays on: without it the solve is two of ~13
        # iterations shorter but moves differ by up to 0.04 ml/s (measured).

    def _vectors(self, dx0, x_target, u_target, u_prev):
        # Preallocated buffers: this runs every cycle, and numpy's small-array
        # overhead is a large share of a sub-millisecond step.
        m, nv = self.model, 2 * self.Nc
        self._c[:nv] = self._c_per_x0 @ dx0 + self._c_per_e0 @ (u_prev - u_target)
        # Level limit of each checked step, less the target and the free response to dx0.
        free = (self._PhiC @ dx0).reshape(self._level_lo.shape)
        np.subtract(m.x_min - x_target, free, out=self._level_lo)
        np.subtract(m.x_max - x_target, free, out=self._level_hi)
        np.subtract(m.u_min, u_target, out=self._flow_lo)
        np.subtract(m.u_max, u_target, out=self._flow_hi)
        return self._c, self._h_l, self._h_u, self._x_l, self._x_u

    def solve(self, dx0: np.ndarray, x_target: np.ndarray, u_target: np.ndarray, u_prev: np.ndarray) -> QpSolution:
        """Plan the moves from dx0 = x_hat - x_target; u_prev is the input applied last cycle."""
        c, h_l, h_u, x_l, x_u = self._vectors(dx0, x_target, u_target, u_prev)
        nv, nr = 2 * self.Nc, self._GammaC.shape[0]
        v = self._unconstrained_per_c @ c[:nv]
        # Strict tests (NaN fails them): a point on or outside a limit goes to PIQP.
        if all_true((v > x_l[:nv]) & (v < x_u[:nv])):
            levels = self._GammaC @ v
            if all_true((levels > h_l[:nr]) & (levels < h_u[nr:])):
                return QpSolution(status=UNCONSTRAINED, solved=True, iterations=0, solve_time_s=0.0,
                                  du=(self.T @ v).reshape(self.N, 2), slack=np.zeros(c.shape[0] - nv))
        self._solver.update(c=c, h_l=h_l, h_u=h_u, x_l=x_l, x_u=x_u)
        status = self._solver.solve()
        info = self._solver.result.info
        solved = status == piqp.PIQP_SOLVED
        z = self._solver.result.x
        du = (self.T @ z[:nv]).reshape(self.N, 2) if solved and all_true(np.isfinite(z)) else None
        return QpSolution(
            status=status.name,
            solved=du is not None,
            iterations=int(info.iter),
            solve_time_s=float(info.run_time),
            du=du,
            slack=z[nv:].copy() if du is not None else None,
        )
