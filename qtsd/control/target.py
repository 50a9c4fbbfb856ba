"""Steady-state target (17), and a constrained least-squares target when (17) breaks a limit.

(17) is square here (4 + 2 rows and columns): [A - I, B; H C, 0] [x; u] =
[-B_d d; r - H C_d d], with the configured disturbance model's B_d and C_d
(an output disturbance moves the level the target must put at r, and the
level limits apply to the level C x + C_d d, not to the state). When its solution needs a flow outside the pump limits or a level
outside the level limits (an unreachable setpoint, a large mismatch, a leak),
the target becomes the steady state of the model that gets h2, h4 as close to
r as the limits allow: flows hard, levels soft with an exact penalty, so the
problem always has a solution. The result says whether it was clipped.
Without a priority, that problem's exact solution comes from an active set whose KKT point passes
the optimality test: the last clipped cycle's (the limits that clip a target stay for many cycles,
and across a re-linearisation), else the limits (17)'s target breaks (the first clip after a
setpoint step), else PIQP's; PIQP's own point only when none passes. In `qtsd bench
--relinearise`, 156 of 158 clipped targets need no PIQP solve. For one active set the KKT point,
its multipliers and every row's gap are affine in [d_hat; r]: that map is solved once per active set
and kept, so a clipped cycle pays one product and two tests.

With a priority (``controller.target_priority``, e.g. h2 before h4) the
constrained target is lexicographic: first the steady state that brings the
first output as close to its setpoint as the limits allow, then, with that
output held there by an equality, the one closest for the other. Without one,
the two errors are traded by the tracking weights. The result names the
outputs that gave way (a target more than GAVE_WAY_MM from the setpoint).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import piqp

from qtsd.control.model import LinearModel, frozen_made, mat_vec, plain_defaults

# A target within this much (internal units: mm, ml/s) of a limit counts as inside.
LIMIT_TOLERANCE = 1e-9
# A multiplier above this (negative) still counts as >= 0 in the exact target's test: rounding, at
# 1e-9 of the level-slack penalty that sets the multipliers' scale.
MULTIPLIER_TOLERANCE = 1e-5
TARGET_GUESSES = 4  # active sets tried before PIQP (--relinearise: every clipped target found in <= 3)
KKT_KEPT = 32  # KKT systems (one per active set) kept solved as affine maps; the plant meets a handful
LEVEL_SLACK_PENALTY = 1e4  # per mm of steady-state level violation; dwarfs any tracking gradient
GAVE_WAY_MM = 1e-3  # a controlled output whose target is further than this from its setpoint gave way
OUTPUTS = ("h2", "h4")  # the controlled outputs, in the order of H
_ONE = np.ones(1)  # the last entry of [d_hat; r; 1], the affine maps' constant column
_SUM, _MIN = np.add.reduce, np.minimum.reduce  # the ufuncs' own methods: ndarray.sum() and .min() are Python wrappers


@dataclass(frozen=True)
class Target:
    """A steady-state target (x, u) and whether the limits clipped it."""
    x: np.ndarray  # scaled deviation from h0
    u: np.ndarray  # scaled deviation from q0
    clipped: bool
    gave_way: tuple[str, ...] = ()  # the controlled outputs (OUTPUTS) whose target is not their setpoint


_TARGET_DEFAULTS = plain_defaults(Target)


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
        self._from_d_times, self._from_r_times = mat_vec(self._from_d), mat_vec(self._from_r)
        self._Cd = model.Cd
        self._output_disturbance = bool(np.any(model.Cd))
        # The limits of [x; u] as one vector each, widened by the tolerance.
        self._lower = np.concatenate([model.x_min, model.u_min]) - LIMIT_TOLERANCE
        self._upper = np.concatenate([model.x_max, model.u_max]) + LIMIT_TOLERANCE
        self._bounds_of_xu = tuple(zip(self._lower.tolist(), self._upper.tolist()))  # compute's test, in floats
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
        # Every constraint as a row of A z >= b over z = [u; s]: level lower, level upper (negated), flow
        # lower, flow upper (negated), s >= 0. Only b's first 8 entries move with d (b_per_q below).
        eye = np.eye(6)
        self._A = np.vstack([Gm[:4], -Gm[4:], eye[:2], -eye[:2], eye[2:]])
        self._stages: tuple
        # c's flow part and b per unit of q = [d_hat; r] (the exact target's affine maps, _solved_by)
        self._levels_per_d = self._steady_inv @ model.Bd + model.Cd  # g, the levels' steady part
        self._b_per_q = np.zeros((16, model.n_disturbances + 2))
        self._b_per_q[:4, :-2], self._b_per_q[4:8, :-2] = -self._levels_per_d, self._levels_per_d
        self._b_limits = np.concatenate([model.x_min, -model.x_max, model.u_min, -model.u_max, np.zeros(4)])
        self._b_per_q1 = np.column_stack([self._b_per_q, self._b_limits])  # b = this @ [q; 1]
        # c, h_l, h_u: the slack penalty and the one-sided rows' infinite bounds never change
        self._stage_vectors = (np.full(6, LEVEL_SLACK_PENALTY), np.full(8, -np.inf), np.full(8, np.inf))
        if self._first is None:
            self._stages = (self._stage(self._tracking_weight),)
        else:  # lexicographic: the first output alone, then the other with the first held by an equality
            alone = np.zeros(2)
            alone[self._first] = self._tracking_weight[self._first]
            other = self._tracking_weight - alone
            held = np.zeros((1, 6))
            held[0, :2] = HG[self._first]
            self._stages = (self._stage(alone), self._stage(other, held))
        self._kkt_maps: dict[bytes, tuple] = {}  # per working set, its KKT point's affine map (_solved_by)
        self._rhs_top: np.ndarray | None = None  # _kkt_rhs_top's, made on first use
        if self._first is None:
            self._solve_flow_bound_sets()
        self.reset()

    def _solve_flow_bound_sets(self) -> None:
        """The clipped targets met are nearly all a flow on its limit with every level inside (all slacks
        0): those 9 active sets are solved now, at the design, not in the first cycle that needs one. The
        systems of one size are solved by one np.linalg.solve on their stack (LAPACK's dgesv on each, as
        one at a time: the same bits); a stack with a singular system is solved one at a time."""
        sets = [np.array(lower_or_upper_0 + lower_or_upper_1 + (12, 13, 14, 15))
                for lower_or_upper_0 in ((), (8,), (10,)) for lower_or_upper_1 in ((), (9,), (11,))]
        solved: dict[bytes, tuple] = {}
        for size in sorted({w.size for w in sets}):
            group = [w for w in sets if w.size == size]
            systems = [self._kkt_system(w) for w in group]
            try:
                solutions = list(np.linalg.solve(np.stack([K for K, _ in systems]), np.stack([r for _, r in systems])))
            except np.linalg.LinAlgError:  # rows dependent in one of them: each alone
                solutions = [self._kkt_solved(*system) for system in systems]
            for working, solution in zip(group, solutions):
                if solution is not None:
                    solved[working.tobytes()] = self._kkt_affine(solution, size)
        for working in sets:  # in the order of the sets, as solved one at a time
            if working.tobytes() in solved:
                self._kkt_maps[working.tobytes()] = solved[working.tobytes()]

    def _stage(self, weight: np.ndarray, equality: np.ndarray | None = None):
        """One least-squares problem over [u; s]: its P, the linear term per (H g - r), and an equality row."""
        HGW = self._HG.T @ np.diag(weight)
        P = np.zeros((6, 6))
        P[:2, :2] = 2 * HGW @ self._HG + 1e-9 * np.eye(2)
        P[2:, 2:] = 1e-6 * np.eye(4)
        return np.asfortranarray(P), HGW, equality

    def reset(self) -> None:
        """New PIQP solvers for the constrained target, set up with neutral vectors when first needed
        (_stage_solvers); no active set known."""
        self._working: list[np.ndarray | None] = [None] * len(self._stages)  # per stage, the last one
        # the kept KKT maps stay: a map is the same whenever it is solved, so the target's bits do not
        # depend on which were kept
        self._solvers: list = []

    def _stage_solvers(self) -> list:
        """PIQP's solver of each stage, set up with neutral vectors the first time a cycle needs one after
        reset() (without a priority, rarely: the exact target's active sets come first): the same set-up as
        reset() made before, so the same bits. Call it before the cycle's _vectors (they share buffers)."""
        if self._solvers:
            return self._solvers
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
        return self._solvers

    def continue_from(self, other: "TargetCalculator") -> None:
        """Start from ``other``'s last active sets (the calculator of the model in use before a
        re-linearisation): the rows are the same, and the limits that clipped the target still do."""
        if len(other._working) == len(self._working):
            self._working = list(other._working)
            working = self._working[0]
            if (self._first is None and working is not None and working.size <= 6
                    and working.tobytes() not in self._kkt_maps):
                # solved now, between cycles, so the first step on this model finds it kept
                affine = self._kkt_map(working)
                if affine is not None:
                    self._kkt_maps[working.tobytes()] = affine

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
        sol = self._from_d_times(d_hat) + self._from_r_times(r)
        # The limits are on the levels: C x + C_d d.
        levels = np.concatenate([sol[:4] + self._Cd @ d_hat, sol[4:]]) if self._output_disturbance else sol
        # NaN compares False, so a non-finite target goes to the constrained problem too. The six tests
        # in floats: four ufunc calls otherwise.
        for value, (lower, upper) in zip(levels.tolist(), self._bounds_of_xu):
            if not lower <= value <= upper:
                return self._constrained(d_hat, r, levels)
        return frozen_made(Target, _TARGET_DEFAULTS, {"x": sol[:4], "u": sol[4:], "clipped": False})

    def _vectors(self, d_hat: np.ndarray, r: np.ndarray, HGW: np.ndarray):
        """c, h_l and h_u of a stage in PIQP's form: buffers, overwritten by the next call (PIQP copies them)."""
        m = self.model
        # g: the steady state of the disturbance alone, as the levels see it (C_d d added).
        g = self._steady_inv @ (m.Bd @ d_hat) + m.Cd @ d_hat
        c, h_l, h_u = self._stage_vectors
        c[:2] = 2 * HGW @ (m.H @ g - r)
        h_l[:4] = m.x_min - g
        h_u[4:] = m.x_max - g
        return c, h_l, h_u

    def _constrained(self, d_hat: np.ndarray, r: np.ndarray, exact_levels: np.ndarray | None = None) -> Target:
        """min ||H y - r||_W^2 + rho * sum(s)  s.t.  y = G u + g, u in limits, x_min - s <= y <= x_max + s
        (y = x + C_d d: the levels).

        With a priority, two such problems: W on the first output alone, then W on the other
        with the first output's steady state held where the first problem put it.
        """
        m = self.model
        # variables: u (2), s (4); a tiny quadratic on s keeps the Hessian definite
        g = self._steady_inv @ (m.Bd @ d_hat)  # the states' part; the levels add C_d d
        u = self._one_stage(d_hat, r, exact_levels) if self._first is None else self._lexicographic(d_hat, r)
        if u is None:
            # PIQP failed a stage: the problem always has a solution, but the solver can stop short of it
            # (its iteration limit; a priority's second stage, whose equality can be degenerate, was
            # measured to in a random case). Never pass garbage on: hold the flows of the exact target,
            # clipped to the pump limits, which can be far from the constrained optimum (4.5 ml/s in
            # that case) but are within the limits and finite.
            u = np.clip(self.exact(d_hat, r)[1], m.u_min, m.u_max)
        x = self._G @ u + g
        miss = np.abs(m.H @ (x + m.Cd @ d_hat) - r) > GAVE_WAY_MM  # on the levels, C_d d included
        gave_way = (OUTPUTS[:1] if miss[0] else ()) + (OUTPUTS[1:] if miss[1] else ())
        return Target(x=x, u=u, clipped=True, gave_way=gave_way)

    def _one_stage(self, d_hat: np.ndarray, r: np.ndarray, exact_levels) -> np.ndarray | None:
        """Without a priority: the flows of the exact optimum by an active set, starting from the last
        clipped cycle's, then from the limits (17)'s target breaks (e.g. the first clip after a setpoint
        step), each corrected by the rows its point breaks and its negative multipliers (TARGET_GUESSES
        in all), else by PIQP's."""
        q = np.concatenate([d_hat, r, _ONE])  # [q; 1]
        z, tries, working = None, 0, self._working[0]
        for start in range(2):
            if start == 1:  # the last cycle's did not lead to it
                working = None if exact_levels is None else self._broken_by(exact_levels)
            while z is None and working is not None and tries < TARGET_GUESSES:
                tries += 1
                z, working = self._solved_by(q, working)
            if z is not None:
                break
        if z is None:
            z = self._piqp_stage(d_hat, r, q)
        m = self.model
        return None if z is None else np.minimum(np.maximum(z[:2], m.u_min), m.u_max)  # np.clip's wrapper: 4 calls more

    def _lexicographic(self, d_hat: np.ndarray, r: np.ndarray) -> np.ndarray | None:
        """With a priority, each stage by PIQP: the first output alone, then the other with the first held.

        A priority's first stage weighs one output only: its flows are loose along the other (a 1e-9
        curvature) and its KKT systems too ill-conditioned to beat PIQP; and PIQP's second stage, called
        only when a guess fails, was measured to fail on a degenerate equality (a random test's setpoint)
        that it solves when called every cycle (its answer depends on what it solved before:
        MpcQp.reset). So with a priority every stage stays PIQP's."""
        m, u = self.model, None
        for (_, HGW, equality), solver in zip(self._stages, self._stage_solvers()):
            c, h_l, h_u = self._vectors(d_hat, r, HGW)
            if equality is None:
                solver.update(c=c, h_l=h_l, h_u=h_u)
            else:  # the first output held at what the first stage reached: HG u = H x - H g
                solver.update(c=c, h_l=h_l, h_u=h_u, b=np.array([self._HG[self._first] @ u]))
            if solver.solve() != piqp.PIQP_SOLVED:
                return None
            u = np.minimum(np.maximum(solver.result.x[:2], m.u_min), m.u_max)
        return u

    def _broken_by(self, exact_levels: np.ndarray) -> np.ndarray:
        """A guess of the active set from (17)'s target ([levels; flows]): the limits it breaks held, and
        the slacks of the tanks whose level it leaves within limits at 0."""
        low, high = exact_levels < self._lower, exact_levels > self._upper
        level = low[:4] | high[:4]
        rows = np.concatenate([low[:4], high[:4], low[4:], high[4:], ~level])
        return rows.nonzero()[0]

    def _piqp_stage(self, d_hat: np.ndarray, r: np.ndarray, q: np.ndarray) -> np.ndarray | None:
        """The one stage by PIQP, then its active set solved exactly; PIQP's own point when that one is
        not optimal; None when PIQP fails."""
        P, HGW, _ = self._stages[0]
        solver = self._stage_solvers()[0]
        c, h_l, h_u = self._vectors(d_hat, r, HGW)
        solver.update(c=c, h_l=h_l, h_u=h_u)
        if solver.solve() != piqp.PIQP_SOLVED:
            return None
        z, _ = self._solved_by(q, _active_rows(solver.result))
        return solver.result.x if z is None else z  # PIQP's own point, to its tolerances

    def _solved_by(self, q: np.ndarray, working) -> tuple[np.ndarray | None, np.ndarray | None]:
        """(z, None): the one stage's exact optimum, when ``working`` (rows of A z >= b held as equalities)
        is its active set: the KKT system solved, then its multipliers >= 0 and every row held tested
        (Nocedal & Wright, Numerical Optimization, 2nd ed., Theorem 16.4); the active set is kept for the
        next cycle. Else (None, the next working set to try: less the rows with a negative multiplier,
        with the rows the point breaks), or (None, None) when there is none.

        For a given working set the KKT point, its multipliers and every row's gap are affine in
        [d_hat; r] (``q`` is [d_hat; r; 1]), so the system is solved once per working set (KKT_KEPT
        kept): a cycle pays one product and two tests."""
        if working.size > 6:
            return None, None
        key = working.tobytes()
        affine = self._kkt_maps.get(key)
        if affine is None:
            affine = self._kkt_map(working)
            if affine is None:
                return None, None
            if len(self._kkt_maps) >= KKT_KEPT:
                self._kkt_maps.clear()
            self._kkt_maps[key] = affine
        per_q1, k = affine
        solution = per_q1 @ q  # [z (6); lam (k); A z - b (16 rows)]
        if not math.isfinite(_SUM(solution)):
            return None, None
        lam, gap = solution[6:6 + k], solution[6 + k:]
        if (k == 0 or _MIN(lam) >= -MULTIPLIER_TOLERANCE) and _MIN(gap) >= -LIMIT_TOLERANCE:
            self._working[0] = working
            return solution[:6], None
        mask = np.zeros(16, dtype=bool)
        mask[working[lam >= -MULTIPLIER_TOLERANCE]] = True
        broken = gap < -LIMIT_TOLERANCE
        # flow bounds (rows 8-11) before level rows, as in MpcQp._guess: a flow past its limit breaks
        # level rows that the flow on its limit meets
        if broken[8:12].any():
            mask[8:12] |= broken[8:12]
        else:
            mask |= broken
        following = mask.nonzero()[0]
        return None, (None if np.array_equal(following, working) else following)

    def _kkt_map(self, working: np.ndarray):
        """(per_q1, k): [z; lam; A z - b] = per_q1 @ [q; 1] for the working set's KKT point; None when its
        rows are dependent (not a usable active set)."""
        solution = self._kkt_solved(*self._kkt_system(working))
        return None if solution is None else self._kkt_affine(solution, working.size)

    @staticmethod
    def _kkt_solved(K: np.ndarray, rhs: np.ndarray) -> np.ndarray | None:
        try:
            return np.linalg.solve(K, rhs)
        except np.linalg.LinAlgError:  # rows dependent
            return None

    def _kkt_affine(self, solution: np.ndarray, k: int) -> tuple:
        """(per_q1, k) of a working set of k rows from its KKT system's solution per unit of [q; 1]."""
        return np.concatenate((solution, self._A @ solution[:6] - self._b_per_q1)), k

    def _kkt_system(self, working: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The KKT matrix of ``working`` held as equalities and its right-hand side per unit of [q; 1]."""
        P = self._stages[0][0]
        k = working.size
        A_w = self._A[working]
        K = np.zeros((6 + k, 6 + k))
        K[:6, :6], K[:6, 6:], K[6:, :6] = P, -A_w.T, A_w
        rhs = np.empty((6 + k, self._b_per_q.shape[1] + 1))
        rhs[:6] = self._kkt_rhs_top()
        rhs[6:, :-1], rhs[6:, -1] = self._b_per_q[working], self._b_limits[working]
        return K, rhs

    def _kkt_rhs_top(self) -> np.ndarray:
        """The KKT right-hand side's first 6 rows per unit of [q; 1], the same for every working set: -c, with
        c = [2 HGW (H g - r); rho] and g = levels_per_d d (the rows below are b_W = b_per_q q + b_limits)."""
        if self._rhs_top is None:
            _, HGW, _ = self._stages[0]
            top = np.zeros((6, self._b_per_q.shape[1] + 1))
            top[:2, :-3] = -2 * HGW @ self.model.H @ self._levels_per_d
            top[:2, -3:-1] = 2 * HGW
            top[2:6, -1] = -self._stage_vectors[0][2:]
            self._rhs_top = top
        return self._rhs_top


def _active_rows(result) -> np.ndarray:
    """The rows of A z >= b (TargetCalculator._A) that PIQP's result holds active: dual above slack."""
    level = np.concatenate([(result.z_l > result.s_l)[:4], (result.z_u > result.s_u)[4:]])
    lower, upper = result.z_bl > result.s_bl, result.z_bu > result.s_bu
    return np.flatnonzero(np.concatenate([level, lower[:2], upper[:2], lower[2:]]))
