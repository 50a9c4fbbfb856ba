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

solve() returns the QP's exact solution by the cheapest of three ways, each
checked against every constraint (active_set.py):
  UNCONSTRAINED  no limit active (at a setpoint, always; in the Table II run 322
                 of 375 cycles): the unconstrained optimum V = -H^-1 c with zero
                 slacks meets every limit, so it is the QP's solution.
  ACTIVE_SET     a limit is active, and the active set of the cycle before (or,
                 first, the limits the unconstrained optimum breaks), corrected a
                 few times by adding the limits its point breaks (flow bounds
                 before level rows) and releasing the ones whose multiplier is
                 negative, gives a KKT point of the whole QP: that point is its
                 solution. The last active set's point is kept between cycles as a
                 map of the next cycle's inputs (prepare), so a cycle that keeps its
                 active set pays one product and the same test. When the guesses go
                 round, the dual active-set method (active_set.py) goes on from the
                 last of them to the optimum, one row joining or leaving a step (on
                 --relinearise, 1 cycle of 2,000, 2 steps). PIQP is not called.
  PIQP_SOLVED    otherwise (the dual method out of steps: not met on any test or bench
                 run) PIQP, on the QP reduced to the level-limit rows seen
                 broken so far (the flow bounds and slacks all kept); every row is
                 then checked and the broken ones added for another solve (an exact
                 outer loop: a relaxation's solution that meets the dropped rows is
                 the full QP's). PIQP's active set is solved exactly (polished) and
                 certified; the full QP in PIQP is the last resort.
An interior-point solver cannot start from a previous solution (PIQP has no warm
start), so the warm start is the active set. The answer is the exact solution in
every path (tests/control/test_qp_fast_path.py holds it to the full QP's within 1e-9
ml/s), not PIQP's approximation of it (5e-5 ml/s, 5.5e-3 with a level limit active: docs/model.md);
only when no active set certifies, not even PIQP's corrected, is PIQP's own point used.
PIQP's dense solver zeroes a row of G for good once both its bounds are infinite
(piqp/dense/data.hpp, disable_inf_constraints, v0.6.2), so rows are not masked by
infinite bounds: the reduced QP is its own solver, set up once with REDUCED_ROWS
slots, its G and bounds updated (an unused slot is the row 0 >= -1).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import piqp

from qtsd.control.active_set import CERTIFY_TOL, ActiveSetQp, Certified
from qtsd.control.model import LinearModel, all_true, frozen_made, mat_vec, plain_defaults
from qtsd.control.riccati import scipy_dare

SLACK_QUADRATIC = 1.0  # per mm^2, only to make the Hessian definite in s
UNCONSTRAINED = "UNCONSTRAINED"  # qp_status when no limit was active and PIQP was not needed
ACTIVE_SET = "ACTIVE_SET"  # qp_status when a guessed active set was certified optimal without PIQP
PIQP_SOLVED = "PIQP_SOLVED"  # PIQP's own status name
SOLVED_STATUSES = (PIQP_SOLVED, UNCONSTRAINED, ACTIVE_SET)  # a plan of this cycle's QP came back
GUESSES = 5  # active sets tried before the dual method: on --relinearise, 5 leave it 1 of 2,000 cycles (4: 5)
REDUCED_ROWS = 16  # level-limit rows of the reduced QP in PIQP (more: the full QP)
REDUCED_ROUNDS = 3  # reduced solves before the full QP
ON_LIMIT = 1e-12  # mm, ml/s: a move or level this close to its limit's wrong side is on it (rounding)
KEPT_MAPS = 4  # active sets whose KKT point is kept as a map of the inputs (prepare), about 20 kB each
_SUM = np.add.reduce  # the ufunc's own method: ndarray.sum() goes through a Python wrapper first
_MIN = np.minimum.reduce  # NaN propagates: the least of gaps with a NaN among them is NaN


@dataclass(frozen=True)
class MpcWeights:
    """The MPC's tuning in internal units (mm, ml/s)."""
    Q: np.ndarray  # 4x4 per mm^2
    R: np.ndarray  # 2x2 per (ml/s)^2
    S: np.ndarray  # 2x2 per (ml/s)^2 of change between cycles
    slack_linear: float  # per mm


@dataclass(frozen=True)
class QpSolution:
    """One cycle's plan and how it was found."""
    status: str  # UNCONSTRAINED, ACTIVE_SET or PIQP's status name, e.g. "PIQP_SOLVED"
    solved: bool
    iterations: int  # PIQP's interior-point iterations, summed over its solves this cycle
    solve_time_s: float  # as measured by PIQP itself; 0 when PIQP was not called
    du: np.ndarray | None  # N x 2 planned moves relative to the target (None when not solved)
    slack: np.ndarray | None
    piqp_solves: int = 0  # PIQP calls this cycle (reduced and full)
    guesses: int = 0  # active sets certified or refused before the answer (UNCONSTRAINED: 0)
    dual_steps: int = 0  # steps of the dual active-set method after the guesses (0: not needed)
    kept_map: bool = False  # ACTIVE_SET by a map kept between cycles (MpcQp.prepare): the last active set's, or
    shifted_map: bool = False  # (True) that set shifted one cycle on (shifted_rows), its point solved exactly


_QP_DEFAULTS = plain_defaults(QpSolution)


@dataclass(frozen=True)
class QpProblem:
    """A cycle's QP in PIQP's form (min 1/2 z'Hq z + c'z, h_l <= G z <= h_u, x_l <= z <= x_u): copies."""
    c: np.ndarray
    h_l: np.ndarray
    h_u: np.ndarray
    x_l: np.ndarray
    x_u: np.ndarray


@dataclass
class PiqpWork:
    """What one cycle's solve cost: PIQP's iterations, its own time, its calls, and the guesses before."""
    iterations: int = 0
    time_s: float = 0.0
    solves: int = 0
    guesses: int = 0

    def count(self, solver) -> None:
        """Add the solve ``solver`` just made."""
        info = solver.result.info
        self.iterations += int(info.iter)
        self.time_s += float(info.run_time)
        self.solves += 1


def terminal_weight(A, B, Q, R) -> np.ndarray:
    """P of the discrete algebraic Riccati equation: the LQR's cost to go, the terminal weight."""
    return scipy_dare(A, B, Q, R)


def blocking_matrix(horizon: int, free_moves: int, m: int = 2) -> np.ndarray:
    """T with dU = T V: step i uses free move min(i, Nc - 1)."""
    T = np.zeros((m * horizon, m * free_moves))
    rows = np.arange(m * horizon)
    T[rows, m * np.minimum(rows // m, free_moves - 1) + rows % m] = 1.0  # one 1 a row, as an identity block
    return T


def block_diagonal(block: np.ndarray, count: int) -> np.ndarray:
    """``count`` copies of ``block`` on the diagonal, zeros elsewhere: np.kron(np.eye(count), block) for a block
    without negative entries (kron's 0 * x is -0.0 for x < 0), by one assignment instead of kron's products."""
    n = block.shape[0]
    out = np.zeros((count * n, count * n))
    out.reshape(count, n, count, n)[np.arange(count), :, np.arange(count), :] = block
    return out


@dataclass(frozen=True)
class HorizonFrame:
    """The parts of the condensed QP that the horizons and weights fix, the same at every operating point: the
    blocking matrix, the stacked weights, the cost of the moves' changes, the limits' rows on the moves and
    slacks. Built once per controller; a re-linearisation's QP takes its design's (MpcQp's ``frame``)."""
    N: int
    Nc: int
    weights: MpcWeights
    T: np.ndarray
    Qbar: np.ndarray  # the stage weights on dx_1..dx_N; the model's terminal weight replaces the last block
    Rbar: np.ndarray
    moves_change_cost: np.ndarray  # D' Sbar D: the cost of u_i - u_{i-1} over the horizon
    c_per_e0: np.ndarray  # c's moves part per unit of u_prev - u_target
    checked_steps: list  # 1-based prediction steps whose level limits are rows
    level_rows: np.ndarray  # the rows of dx_1..dx_N (stacked) at those steps
    bound_rows: np.ndarray  # the rows of A z >= b after the level rows: move lower, move upper (negated), slacks
    E: np.ndarray  # the checked steps' identity blocks, stacked (levels)
    E_u: np.ndarray  # the free moves' identity blocks, stacked (flows)


def horizon_frame(horizon: int, control_horizon: int, weights: MpcWeights) -> HorizonFrame:
    """The QP's parts that do not depend on the model (HorizonFrame), for horizon N and Nc free moves."""
    n, m, N, w = 4, 2, horizon, weights
    Nc = min(control_horizon, horizon)
    T = blocking_matrix(N, Nc)
    Sbar = block_diagonal(w.S, N)
    D = np.eye(m * N) - np.eye(m * N, k=-m)  # Delta u_i = du_i - du_{i-1}
    steps = [k + 1 for k in checked_steps(N, Nc)]
    nu, ns = m * Nc, 8
    eye = np.eye(nu + ns)
    return HorizonFrame(
        N=N, Nc=Nc, weights=w, T=T, Qbar=block_diagonal(w.Q, N), Rbar=block_diagonal(w.R, N),
        moves_change_cost=D.T @ Sbar @ D, c_per_e0=-2 * T.T @ D.T @ Sbar[:, :m], checked_steps=steps,
        level_rows=(n * (np.array(steps) - 1)[:, None] + np.arange(n)).ravel(),
        bound_rows=np.vstack([eye[:nu], -eye[:nu], eye[nu:]]),
        E=np.tile(np.eye(n), (len(steps), 1)), E_u=np.tile(np.eye(m), (Nc, 1)))


def prediction_matrices(A: np.ndarray, B: np.ndarray, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """Phi, Gamma of dx_1..dx_N = Phi dx_0 + Gamma dU; block (i, j) of Gamma is A^(i-j) B for j <= i."""
    n, m, N = A.shape[0], B.shape[1], horizon
    powers = np.empty((N + 1, n, n))
    powers[0] = np.eye(n)
    for k in range(N):
        powers[k + 1] = A @ powers[k]
    rows, cols = np.tril_indices(N)
    blocks = np.zeros((N, N, n, m))
    blocks[rows, cols] = powers[rows - cols] @ B
    return powers[1:].reshape(n * N, n), blocks.transpose(0, 2, 1, 3).reshape(n * N, m * N)


def checked_steps(horizon: int, free_moves: int) -> list[int]:
    """Prediction steps (0-based) whose level limits the QP holds.

    Every step while moves are free, then every second step: the held input gives a smooth
    approach there, and the QP's cost grows with the number of rows far more than with its
    variables (docs/model.md gives the measured times per row count, with date and load)."""
    N, Nc = horizon, free_moves
    return sorted(set(range(Nc)) | set(range(Nc + 1, N, 2)) | {N - 1})


def shifted_rows(steps: list, free_moves: int, n_rows: int) -> tuple[np.ndarray, np.ndarray]:
    """Where each row of A z >= b (mpc.py's order) goes when a plan moves one cycle on: (to, also), -1 for none.

    A free move's bounds become the move before's (move 0's were applied: gone); the held last move's stay,
    and also become the move before's (the new last move and the one before are both the old last). A level
    row of a step within the free moves becomes the step before's (step 1's: gone); the later checked steps,
    every second one, keep theirs (the held input's approach is smooth). The slacks' rows stay. A guess
    only: a map of the set it gives is kept between cycles, and used only when its point passes the test."""
    n_level = 8 * len(steps)
    nr, nv, eye4 = n_level // 2, 2 * free_moves, np.arange(4)
    to, also = np.arange(n_rows), np.full(n_rows, -1)
    position = {step: i for i, step in enumerate(steps)}
    for i, step in enumerate(steps):
        if step <= free_moves:
            for side in (0, nr):
                to[side + 4 * i + eye4] = side + 4 * position[step - 1] + eye4 if step - 1 in position else -1
    moves = np.arange(nv)
    for side in (n_level, n_level + nv):
        to[side + moves] = np.where(moves >= 2, side + moves - 2, -1)
        held = side + nv - 2 + np.arange(2)
        to[held] = held
        if free_moves >= 2:
            also[held] = held - 2
    return to, also


class MpcQp:
    """The condensed QP of one linear model: set up once, its vectors updated each cycle."""

    def __init__(self, model: LinearModel, horizon: int, control_horizon: int, weights: MpcWeights,
                 max_iter: int = 100, terminal_P: np.ndarray | None = None, frame: HorizonFrame | None = None):
        """``terminal_P``: the terminal weight when the caller has solved its Riccati equation
        (the successive linearisation, qtsd.control.riccati); None: solved here. ``frame``: the model-free
        parts of a QP of the same horizons and weights (another MpcQp's ``frame``); None: built here."""
        N, Nc = horizon, min(control_horizon, horizon)
        if frame is None or (frame.N, frame.Nc) != (N, Nc) or frame.weights is not weights:
            frame = horizon_frame(N, Nc, weights)
        self.frame = frame
        self.model, self.N, self.Nc, self.weights = model, N, Nc, weights
        self.T = frame.T
        P = terminal_weight(model.A, model.B, weights.Q, weights.R) if terminal_P is None else terminal_P
        self.terminal_P = P
        self.Phi, Gamma = prediction_matrices(model.A, model.B, N)
        GammaT = Gamma @ self.T
        self._cost(Gamma, GammaT, P)
        self.checked_steps = frame.checked_steps
        self._limits(GammaT)
        self._affine()
        self._built_max_iter = self._max_iter = max_iter
        self._run_state()

    def _run_state(self) -> None:
        """What a run changes, as the design leaves it: the vectors, the last answer, fresh solvers."""
        self._buffers()
        self._max_iter = self._built_max_iter
        # False: every QP with an active limit goes to PIQP (for tests and the bench's comparison)
        self.certify_guesses = True
        self.last: QpSolution | None = None  # the last solve()'s answer
        self._kept_refusal: Certified | None = None  # the last active set's kept map refused this cycle
        self._active.start(np.zeros(self._n_vars), gap=np.zeros(self._n_rows))
        self._active.dual_steps = 0
        self.reset()

    def as_built(self) -> None:
        """This QP as its constructor left it, for a new run on the same design (a campaign's worker keeps
        the design of its runs' configuration: qtsd.campaign.worker). Beyond reset(), which a running
        controller calls on a kept operating point: the buffers that reset() sets up the solvers from (the
        reduced QP's rows), the last answer and refusal, the iteration limit; every matrix of the design
        is computed once and only read by a run. tests/campaign/test_design_reuse.py holds a run on a
        used design to a fresh design's, bit for bit."""
        self._run_state()

    def _cost(self, Gamma: np.ndarray, GammaT: np.ndarray, P: np.ndarray) -> None:
        """Hq and the linear term's parts (PIQP minimises 1/2 z'Hq z + c'z: Hq is twice the Hessian)."""
        n, m, w, T, frame = 4, 2, self.weights, self.T, self.frame
        Qbar = frame.Qbar.copy()
        Qbar[-n:, -n:] = P
        Huu = T.T @ (Gamma.T @ Qbar @ Gamma + frame.Rbar + frame.moves_change_cost) @ T
        # c per unit dx_0 and per unit u_prev - u_target
        self._c_per_x0 = 2 * GammaT.T @ Qbar @ self.Phi
        self._c_per_e0 = frame.c_per_e0
        nu, ns = m * self.Nc, 8
        H = np.zeros((nu + ns, nu + ns))  # [Huu, 0; 0, SLACK_QUADRATIC I]
        H[:nu, :nu], H[nu:, nu:] = Huu, SLACK_QUADRATIC * np.eye(ns)
        self.Hq = 2 * H
        self._c_slack = np.full(ns, w.slack_linear)
        # for the unconstrained optimum of the moves (PIQP's c is the linear term of 1/2 z'Hq z)
        self._unconstrained_per_c = -np.linalg.inv(self.Hq[:nu, :nu])
        self._H_inv = np.zeros((nu + ns, nu + ns))
        self._H_inv[:nu, :nu], self._H_inv[nu:, nu:] = -self._unconstrained_per_c, np.eye(ns) / (2 * SLACK_QUADRATIC)
        self._slack_free = -self._c_slack / (2 * SLACK_QUADRATIC)  # the slacks' optimum without s >= 0

    def _limits(self, GammaT: np.ndarray) -> None:
        """G for PIQP, and every constraint as a row of A z >= b for the exact solutions."""
        nu, ns, frame = 2 * self.Nc, 8, self.frame
        rows_idx = frame.level_rows
        self._GammaC, self._PhiC = GammaT[rows_idx], self.Phi[rows_idx]
        nr, E = len(rows_idx), frame.E
        G = np.zeros((2 * nr, nu + ns))
        G[:nr, :nu] = G[nr:, :nu] = self._GammaC
        G[:nr, nu:nu + 4] = E  # Gamma T V + s_lo >= lo
        G[nr:, nu + 4:] = -E  # Gamma T V - s_hi <= hi
        self.G = G
        # rows: level lower, level upper (negated), move lower, move upper (negated), slacks >= 0
        A = np.vstack([G[:nr], -G[nr:], frame.bound_rows])
        self._active = ActiveSetQp(self.Hq, A, self._H_inv)
        self._n_rows, self._n_level, self._n_vars = A.shape[0], 2 * nr, nu + ns
        self._n_moves_rows = 2 * nr + 2 * nu  # the level and flow rows: what the moves alone must meet
        self._shift_to, self._shift_also = shifted_rows(self.frame.checked_steps, self.Nc, self._n_rows)

    def _buffers(self) -> None:
        """Preallocated vectors with views, filled by broadcasting: numpy's small-array overhead is a
        large share of a sub-millisecond step."""
        n, m, nu, ns, nr = 4, 2, 2 * self.Nc, 8, self._n_level // 2
        k = len(self.checked_steps)
        self._c = np.concatenate([np.zeros(nu), self._c_slack])
        self._b = np.zeros(self._n_rows)  # A z >= b; the slacks' rows stay 0
        self._level_lo = self._b[:nr].reshape(k, n)
        self._level_hi_neg = self._b[nr:2 * nr].reshape(k, n)
        self._flow_lo = self._b[2 * nr:2 * nr + nu].reshape(self.Nc, m)
        self._flow_hi_neg = self._b[2 * nr + nu:2 * nr + 2 * nu].reshape(self.Nc, m)
        self._h_l = np.full(2 * nr, -np.inf)
        self._h_u = np.full(2 * nr, np.inf)
        self._x_l = np.zeros(nu + ns)
        self._x_u = np.full(nu + ns, np.inf)
        self._reduced_G = np.zeros((REDUCED_ROWS, nu + ns), order="F")
        self._reduced_h_l = np.full(REDUCED_ROWS, -1.0)  # an unused row: 0 >= -1
        self._reduced_h_u = np.full(REDUCED_ROWS, np.inf)
        self._working_mask = np.zeros(self._n_rows, dtype=bool)

    def _affine(self) -> None:
        """The cycle's unconstrained plan and every row's gap there as one affine map of its inputs.

        c and b (_vectors), so the unconstrained optimum v = -H^-1 c and A [v; 0] - b, are linear in
        w = [dx0, x_target, u_target, u_prev] plus the limits: one product with a fixed matrix replaces
        a dozen small products and subtractions each cycle (numpy's cost per call is most of a step)."""
        n, m, nv, nr = 4, 2, 2 * self.Nc, self._n_level // 2
        k, model = len(self.checked_steps), self.model
        E, E_u, zero = self.frame.E, self.frame.E_u, np.zeros
        # c's moves part and b's level and flow rows per unit of w (columns dx0, x_target, u_target, u_prev)
        c_per_w = np.hstack([self._c_per_x0, zero((nv, n)), -self._c_per_e0, self._c_per_e0])
        b_per_w = np.vstack([np.hstack([-self._PhiC, -E, zero((nr, 2 * m))]),
                             np.hstack([self._PhiC, E, zero((nr, 2 * m))]),
                             np.hstack([zero((nv, 2 * n)), -E_u, zero((nv, m))]),
                             np.hstack([zero((nv, 2 * n)), E_u, zero((nv, m))]),
                             zero((8, 2 * n + 2 * m))])
        b_limits = np.concatenate([np.tile(model.x_min, k), -np.tile(model.x_max, k), np.tile(model.u_min, self.Nc),
                                   -np.tile(model.u_max, self.Nc), zero(8)])
        v_per_w = self._unconstrained_per_c @ c_per_w
        # [dU; A [v; 0] - b] = plan_gap @ [w; 1]: the limits in the last column
        self._plan_gap = np.vstack([np.hstack([self.T @ v_per_w, zero((2 * self.N, 1))]),
                                    np.hstack([self._active.A[:, :nv] @ v_per_w - b_per_w, -b_limits[:, None]])])
        self._w = np.concatenate([zero(2 * n + 2 * m), [1.0]])  # [w; 1] of the last solve (PIQP's paths read it)
        self._w_inputs = self._w[:-1]  # the view a solve fills
        self._plan_gap_times = mat_vec(self._plan_gap)
        # the slacks at their own unconstrained optimum: what they add to every row's gap
        self._gap_of_free_slacks = self._active.A[:, nv:] @ self._slack_free
        # z_free = [v; the slacks' optimum] and A z_free - b as maps of [w; 1], for the kept active sets
        self._z_free_map = zero((nv + 8, 2 * n + 2 * m + 1))
        self._z_free_map[:nv, :-1], self._z_free_map[nv:, -1] = v_per_w, self._slack_free
        self._gap_free_map = self._plan_gap[2 * self.N:].copy()
        self._gap_free_map[:, -1] += self._gap_of_free_slacks
        self._kept: dict[bytes, np.ndarray] = {}  # per active set: [dU; s; lam; A z - b] = this @ [w; 1] (prepare)

    def reset(self) -> None:
        """New PIQP solvers, set up with neutral vectors when first needed (_piqp_solvers); every cycle after
        that only updates.

        PIQP's answer depends in its last bits on what the solver solved before (measured:
        the same QP solved twice in a row differs by ~4e-16), and the first active set tried
        is the last cycle's. A fresh start after each reset makes a controller's flows depend
        only on its inputs since start or reset, so a replay from either point reproduces them.
        """
        n, m = 4, 2
        self._last_active: np.ndarray | None = None
        self._vectors(np.zeros(n), np.zeros(n), np.zeros(m), np.zeros(m))
        self._w[:-1], self._vectors_stale = 0.0, False
        self._kept.clear()  # the maps give the same plan to rounding, but a replay from here must give the same bits
        self._shift: tuple | None = None  # (the last active set's bytes, its shifted set or None), prepare's
        self._solver: Any = None  # set up when a cycle first needs PIQP (_piqp_solvers): most runs never do
        self._reduced: Any = None

    def _piqp_solvers(self) -> None:
        """PIQP's solvers of the full and the reduced QP, set up with the neutral vectors (those of reset()) the
        first time a cycle needs one after reset(): the same set-up, then the same updates and solves, as when
        they were set up by reset() itself, so the same bits; a run that never calls PIQP does not pay it."""
        if self._solver is not None:
            return
        n, m = 4, 2
        self._vectors(np.zeros(n), np.zeros(n), np.zeros(m), np.zeros(m))
        self._vectors_stale = False
        p = self._piqp_vectors()
        self._solver = self._new_solver()
        self._solver.setup(np.asfortranarray(self.Hq), p.c, None, None, np.asfortranarray(self.G),
                           p.h_l, p.h_u, p.x_l, p.x_u)
        self._reduced = self._new_solver()
        self._reduced.setup(np.asfortranarray(self.Hq), p.c, None, None, self._reduced_G,
                            self._reduced_h_l, self._reduced_h_u, p.x_l, p.x_u)
        # PIQP's duality-gap test stays on: without it the solve is two of ~13
        # iterations shorter but moves differ by up to 0.04 ml/s (measured).
        self._vectors_stale = True  # the buffers hold the neutral vectors: this cycle's come back from [w; 1]

    def _new_solver(self):
        solver = piqp.DenseSolver()
        s = solver.settings
        s.verbose = False
        s.max_iter = self._max_iter
        s.compute_timings = True
        return solver

    @property
    def max_iter(self) -> int:
        """PIQP's iteration limit (controller.solver_max_iter)."""
        return self._max_iter

    @max_iter.setter
    def max_iter(self, value: int) -> None:
        """Set the limit on every PIQP solver of this QP."""
        self._max_iter = int(value)
        for solver in (self._solver, self._reduced):
            if solver is not None:  # else set up with it (_new_solver)
                solver.settings.max_iter = self._max_iter

    def _vectors(self, dx0, x_target, u_target, u_prev) -> None:
        m, nv = self.model, 2 * self.Nc
        self._c[:nv] = self._c_per_x0 @ dx0 + self._c_per_e0 @ (u_prev - u_target)
        # Level limit of each checked step, less the target and the free response to dx0.
        free = (self._PhiC @ dx0).reshape(self._level_lo.shape)
        np.subtract(m.x_min - x_target, free, out=self._level_lo)
        np.subtract(free, m.x_max - x_target, out=self._level_hi_neg)
        np.subtract(m.u_min, u_target, out=self._flow_lo)
        np.subtract(u_target, m.u_max, out=self._flow_hi_neg)

    def _piqp_vectors(self) -> QpProblem:
        """This cycle's bounds in PIQP's form (views of buffers: copy to keep)."""
        nr, nv = self._n_level // 2, 2 * self.Nc
        if self._vectors_stale:  # the last solve found its plan from the affine map alone
            w = self._w
            self._vectors(w[:4], w[4:8], w[8:10], w[10:12])
            self._vectors_stale = False
        b = self._b
        self._h_l[:nr] = b[:nr]
        np.negative(b[nr:2 * nr], out=self._h_u[nr:])
        self._x_l[:nv] = b[2 * nr:2 * nr + nv]
        np.negative(b[2 * nr + nv:2 * nr + 2 * nv], out=self._x_u[:nv])
        return QpProblem(self._c, self._h_l, self._h_u, self._x_l, self._x_u)

    def problem(self) -> QpProblem:
        """A copy of the QP of the last solve() in PIQP's form, to solve again elsewhere (the bench)."""
        p = self._piqp_vectors()
        return QpProblem(*(np.copy(v) for v in (p.c, p.h_l, p.h_u, p.x_l, p.x_u)))

    def unconstrained_gains(self) -> tuple[np.ndarray, np.ndarray]:
        """(K_x, K_e): with no limit active, the first move is K_x dx0 + K_e (u_prev - u_target)."""
        first = self._unconstrained_per_c[:2]
        return first @ self._c_per_x0, first @ self._c_per_e0

    def solve(self, dx0: np.ndarray, x_target: np.ndarray, u_target: np.ndarray, u_prev: np.ndarray) -> QpSolution:
        """Plan the moves from dx0 = x_hat - x_target; u_prev is the input applied last cycle.
        The answer is also kept as ``last`` (the bench reads its PIQP solves and guesses there)."""
        self.last = self._plan_moves(dx0, x_target, u_target, u_prev)
        return self.last

    def prepare(self) -> None:
        """Between cycles: the last active set's KKT point as a map of the next cycle's inputs, so a cycle
        whose active set is the last one's (a limit held for many cycles, the first cycle after a
        re-linearisation) pays one product and one test; and the same for that set shifted one cycle on
        (shifted_rows): in a transient the moves on a limit move one move earlier every cycle, and that set
        is the next cycle's more often than the last one is. KEPT_MAPS kept; reset() drops them."""
        working = self._last_active
        if working is None or not self.certify_guesses:
            return
        key = working.tobytes()
        self._keep_map(working, key)
        if self._shift is None or self._shift[0] != key:
            to, also = self._shift_to[working], self._shift_also[working]
            shifted = np.unique(np.concatenate((to[to >= 0], also[also >= 0])))
            # a set of the slacks' rows alone is the unconstrained optimum's, which the cycle tests first
            useful = 0 < shifted.size <= self._n_vars and shifted[0] < self._n_moves_rows and shifted.tobytes() != key
            self._shift = (key, shifted if useful else None)
        if self._shift[1] is not None:
            self._keep_map(self._shift[1], key)

    def _keep_map(self, working: np.ndarray, protected: bytes) -> None:
        """``working``'s KKT point, multipliers and gaps kept as one map of [w; 1] (none when its rows are
        dependent); when KEPT_MAPS are kept, all but the ``protected`` one go first."""
        key = working.tobytes()
        if key in self._kept:
            return
        solved = self._active.affine_kkt(working, self._z_free_map, self._gap_free_map)
        if solved is None:
            return
        z, lam, gap = solved
        if len(self._kept) >= KEPT_MAPS:
            kept = self._kept.get(protected)
            self._kept.clear()
            if kept is not None:
                self._kept[protected] = kept
        self._kept[key] = np.concatenate((self.T @ z[:2 * self.Nc], z[2 * self.Nc:], lam, gap))  # C-contiguous

    def _kept_solution(self, w: np.ndarray, du: np.ndarray, gap: np.ndarray) -> QpSolution | None:
        """The plan by the last active set's kept map (prepare) when its KKT point passes the optimality test
        (multipliers and every row's gap >= -CERTIFY_TOL, as certify()'s): the QP's solution. Else, when the
        last set shifted one cycle on passes it by its map, that set's point solved as certify() solves it
        (the same bits as the guesses give when they end there, at a fraction of their cost). The last set's
        refusal is kept as the first guess's certificate. ``du``, ``gap``: the unconstrained plan and gaps."""
        self._kept_refusal = None
        working = self._last_active
        if working is None:
            return None
        kept = self._kept.get(working.tobytes())
        if kept is None:
            return None
        out, nd = kept.dot(w), 2 * self.N  # kept is np.concatenate's, C-contiguous: as @ (model.mat_vec)
        if not math.isfinite(_SUM(out)):
            return None
        if all_true(out[nd + 8:] >= -CERTIFY_TOL):
            return frozen_made(QpSolution, _QP_DEFAULTS, {
                "status": ACTIVE_SET, "solved": True, "iterations": 0, "solve_time_s": 0.0,
                "du": out[:nd].reshape(self.N, 2), "slack": out[nd:nd + 8], "guesses": 1, "kept_map": True})
        found = self._by_shifted_map(w, working, du, gap)
        if found is None:  # certify()'s refusal of the last set, for the first guess
            lam, gap = out[nd + 8:nd + 8 + working.size], out[nd + 8 + working.size:]
            self._kept_refusal = Certified(lam=lam, working=working, optimal=False,
                                           violated=(gap < -CERTIFY_TOL).nonzero()[0],
                                           released=working[lam < -CERTIFY_TOL], gap=gap)
        return found

    def _by_shifted_map(self, w: np.ndarray, working: np.ndarray, du: np.ndarray, gap: np.ndarray) -> QpSolution | None:
        """The plan of ``working`` shifted one cycle on (prepare), when its kept map passes the optimality test:
        its point by ActiveSetQp.exact_point, as certify() and point() make it for the guesses."""
        shift = self._shift
        if shift is None or shift[1] is None or shift[0] != working.tobytes():
            return None
        shifted = shift[1]
        kept = self._kept.get(shifted.tobytes())
        if kept is None:
            return None
        test = kept[2 * self.N + 8:].dot(w)  # the multipliers and gaps: the test alone
        if not (math.isfinite(_SUM(test)) and all_true(test >= -CERTIFY_TOL)):
            return None
        self._start_guesses(du, gap)
        z = self._active.exact_point(shifted)
        if z is None:
            return None
        self._last_active = shifted
        return self._solution(ACTIVE_SET, z, guesses=2, kept_map=True, shifted_map=True)

    def _start_guesses(self, du: np.ndarray, gap: np.ndarray) -> np.ndarray:
        """The active-set solver's start from the unconstrained plan ``du`` and its rows' gaps: the moves' free
        optimum with the slacks' (_slack_free), and the gaps with those slacks; returns the gaps."""
        return self._active.start(np.concatenate([du[:2 * self.Nc], self._slack_free]), gap=gap + self._gap_of_free_slacks)

    def _plan_moves(self, dx0, x_target, u_target, u_prev) -> QpSolution:
        w = self._w
        np.concatenate((dx0, x_target, u_target, u_prev), out=self._w_inputs)  # w[:12]: one call, not four
        self._vectors_stale = True  # c and b are filled only for PIQP's paths (_piqp_vectors)
        nd = 2 * self.N
        plan_gap = self._plan_gap_times(w)
        du, gap = plan_gap[:nd], plan_gap[nd:]
        # The unconstrained optimum that meets every limit is the QP's optimum (its multipliers all 0),
        # one on a limit too: the exact target puts the flows of an unreachable setpoint on their
        # limit to the last bit, and the steady moves there are 0 to rounding. NaN fails the test
        # (the least of the gaps is NaN then: every row > -ON_LIMIT in one reduction, not three calls).
        # (Tested before the kept map, whose point is then the same: the status says which.)
        if _MIN(gap[:self._n_moves_rows]) > -ON_LIMIT:
            self._last_active = None
            return frozen_made(QpSolution, _QP_DEFAULTS, {
                "status": UNCONSTRAINED, "solved": True, "iterations": 0, "solve_time_s": 0.0,
                "du": du.reshape(self.N, 2), "slack": np.zeros(8)})
        kept = self._kept_solution(w, du, gap) if self.certify_guesses else None
        if kept is not None:
            return kept
        gap = self._start_guesses(du, gap)
        tried: list[np.ndarray] = []
        if self.certify_guesses:
            found, dual_steps = self._guess(self._first_guess(gap), tried, self._kept_refusal), 0
            self._kept_refusal = None
            if found is None:  # the guesses went round: the dual active-set method from the last one usable
                found = self._active.dual_solve(self._usable)
                dual_steps = self._active.dual_steps
                if found is not None:
                    self._last_active = found.working
            if found is not None:
                return self._solution(ACTIVE_SET, self._active.point(found), guesses=min(len(tried), GUESSES),
                                      dual_steps=dual_steps)
        return self._piqp(gap, tried)

    def continue_from(self, other: "MpcQp") -> None:
        """Start from ``other``'s last active set (the QP of the model in use before a re-linearisation):
        the constraints are the same rows, and the first cycle on the new model usually has the same
        ones active."""
        if other._last_active is not None and other._n_rows == self._n_rows:
            self._last_active = other._last_active.copy()

    def solve_full(self, problem: QpProblem) -> np.ndarray | None:
        """``problem`` solved by PIQP on the full QP as it stands (update, solve): z, or None if not solved."""
        self._piqp_solvers()
        self._solver.update(c=problem.c, h_l=problem.h_l, h_u=problem.h_u, x_l=problem.x_l, x_u=problem.x_u)
        return self._solver.result.x if self._solver.solve() == piqp.PIQP_SOLVED else None

    def _first_guess(self, gap: np.ndarray) -> np.ndarray:
        """The last cycle's active set; none: the bounds the unconstrained optimum breaks (the slacks' always)."""
        if self._last_active is not None:
            return self._last_active
        nl = self._n_level
        return nl + (gap[nl:] < 0.0).nonzero()[0]

    def _guess(self, start: np.ndarray, tried: list[np.ndarray], refused: Certified | None = None) -> Certified | None:
        """The working set ``start``, corrected by adding the rows its point breaks and releasing those
        with a negative multiplier, GUESSES times. ``tried`` gets each working set certified or refused,
        then the next one it would have tried. ``refused``: start's own refusal, when its kept map made it."""
        mask = self._working_mask
        mask[:] = False
        mask[start] = True
        self._usable: np.ndarray | Certified = start[:0]  # the last set with a KKT point: the dual method's start
        for _ in range(GUESSES):
            working = mask.nonzero()[0]  # sorted: the same set gives the same bits (np.flatnonzero: 8 Python calls)
            tried.append(working)
            cert, refused = (refused, None) if refused is not None else (self._active.certify(working), None)
            if cert is None:
                return None
            self._usable = cert
            if cert.optimal:
                self._last_active = working
                return cert
            mask[cert.released] = False
            # Flow bounds before level rows: the active sets met are nearly all flow bounds (and the slacks),
            # while a point short of its bounds breaks a flood of level rows that its bounds would meet
            # (measured on --relinearise: fewer guesses and dual steps). The level rows come when no bound is broken.
            violated = cert.violated
            bounds = violated[violated >= self._n_level]
            mask[bounds if bounds.size else violated] = True
            if bounds.size and np.count_nonzero(mask) > self._n_vars:  # dependent: the bounds stay, the level rows go
                mask[:self._n_level] = False
        tried.append(mask.nonzero()[0])  # the last set held and the rows its point broke
        return None

    def _piqp(self, gap: np.ndarray, tried: list[np.ndarray]) -> QpSolution:
        """PIQP on the reduced QP, its active set certified; rows it broke added; last, the full QP."""
        nl = self._n_level
        if tried:  # the level rows of the next set the guesses would have tried: near the solution
            rows = tried[-1][tried[-1] < nl]
        else:  # no guesses: the rows the unconstrained optimum breaks (NaN too)
            rows = np.flatnonzero(~(gap[:nl] >= 0.0))
        stats = PiqpWork(guesses=min(len(tried), GUESSES))
        self._piqp_solvers()
        p = self._piqp_vectors()
        for _ in range(REDUCED_ROUNDS):
            if rows.size > REDUCED_ROWS:
                break
            status, working = self._solve_reduced(rows, p, stats)
            if status != piqp.PIQP_SOLVED:
                break
            cert = self._guess(working, [])  # PIQP's active set, corrected if a row is off by rounding
            if cert is not None:
                return self._solution(PIQP_SOLVED, self._active.point(cert), stats)
            z = self._reduced.result.x  # the rows PIQP's own point breaks join the reduced QP
            broken = np.flatnonzero(~(self._active.A[:nl] @ z - self._b[:nl] >= -CERTIFY_TOL))
            rows = np.union1d(rows, np.union1d(broken, working[working < nl]))
        return self._solve_whole(p, stats)

    def _solve_reduced(self, rows: np.ndarray, p: QpProblem, stats: PiqpWork) -> tuple:
        """PIQP on the QP with only ``rows`` of the level limits (as A z >= b); its status and active set."""
        k = rows.size
        self._reduced_G[:k] = self._active.A[rows]
        self._reduced_G[k:] = 0.0
        self._reduced_h_l[:k] = self._b[rows]
        self._reduced_h_l[k:] = -1.0
        s = self._reduced
        s.update(c=p.c, G=self._reduced_G, h_l=self._reduced_h_l, h_u=self._reduced_h_u, x_l=p.x_l, x_u=p.x_u)
        status = s.solve()
        stats.count(s)
        r = s.result
        active_rows = rows[(r.z_l > r.s_l)[:k]]
        return status, np.union1d(active_rows, self._active_bounds(r))

    def _active_bounds(self, r) -> np.ndarray:
        """The bound rows (of A z >= b) that PIQP's result holds active: dual above slack."""
        nl, nv = self._n_level, 2 * self.Nc
        lower = np.flatnonzero(r.z_bl > r.s_bl)  # z index: moves, then slacks
        upper = np.flatnonzero((r.z_bu > r.s_bu)[:nv])
        return np.concatenate([np.where(lower < nv, nl + lower, nl + nv + lower), nl + nv + upper]).astype(int)

    def _solve_whole(self, p: QpProblem, stats: PiqpWork) -> QpSolution:
        """PIQP on the full QP (the last resort), polished when its active set certifies."""
        s = self._solver
        s.update(c=p.c, h_l=p.h_l, h_u=p.h_u, x_l=p.x_l, x_u=p.x_u)
        status = s.solve()
        stats.count(s)
        r = s.result
        if status != piqp.PIQP_SOLVED or not all_true(np.isfinite(r.x)):
            self._last_active = None
            return QpSolution(status=status.name, solved=False, iterations=stats.iterations,
                              solve_time_s=stats.time_s, du=None, slack=None, piqp_solves=stats.solves,
                              guesses=stats.guesses)
        nr = self._n_level // 2
        working = np.union1d(np.concatenate([np.flatnonzero((r.z_l > r.s_l)[:nr]),
                                             nr + np.flatnonzero((r.z_u > r.s_u)[nr:])]), self._active_bounds(r))
        cert = self._guess(working, [])
        if cert is None:  # PIQP's own point, to its tolerances
            self._last_active = None
            return self._solution(status.name, r.x.copy(), stats)
        return self._solution(status.name, self._active.point(cert), stats)


    def _solution(self, status: str, z: np.ndarray, work: PiqpWork | None = None, guesses: int = 0,
                  dual_steps: int = 0, kept_map: bool = False, shifted_map: bool = False) -> QpSolution:
        nv, w = 2 * self.Nc, work or PiqpWork(guesses=guesses)
        return QpSolution(status=status, solved=True, iterations=w.iterations, solve_time_s=w.time_s,
                          du=(self.T @ z[:nv]).reshape(self.N, 2), slack=z[nv:].copy(), piqp_solves=w.solves,
                          guesses=w.guesses, dual_steps=dual_steps, kept_map=kept_map, shifted_map=shifted_map)
