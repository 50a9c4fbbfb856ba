"""A convex QP's exact solution from a guess of its active set, and the certificate that it is optimal.

The QP is min 1/2 z'Hz + c'z subject to A z >= b (every constraint, bounds included, as one row of
A), with H positive definite. For a working set W of rows held as equalities, the KKT system

    H z - A_W' lam = -c,    A_W z = b_W

has one solution when A_W has full row rank; with z_free = -H^-1 c it is
lam = (A_W H^-1 A_W')^-1 (b_W - A_W z_free) and z = z_free + H^-1 A_W' lam. That z is the QP's
optimum exactly when lam >= 0 and every other row holds (A z >= b): those are the KKT conditions of
the whole QP, and with H positive definite its optimum is unique (Nocedal & Wright, Numerical
Optimization, 2nd ed., Theorem 16.4 and section 16.5, the active-set method's optimality test).

So a guess is never trusted: ``certify`` accepts it only with those conditions met to CERTIFY_TOL,
far below anything a pump or a level sensor resolves, and returns the rows that broke them
otherwise. When guesses go round, ``dual_solve`` walks from one to the optimum by the dual
active-set method, whose every step keeps lam >= 0 and whose end is certified the same way.
Pure numpy, no I/O, no clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg.lapack import dposv  # LAPACK's Cholesky solve, without scipy.linalg.solve's checks (~10 us)

# Rounding in a 24-variable KKT solve stays near 1e-13 (mm, ml/s, and the cost's gradient in the
# same units); a row violated or a multiplier negative by more than this is a wrong guess.
CERTIFY_TOL = 1e-9
_SUM = np.add.reduce  # the ufunc's own method: ndarray.sum() goes through a Python wrapper first
DUAL_STEPS = 60  # dual steps (a row joins or leaves) before giving up; `qtsd bench --relinearise` needs at most 10


@dataclass(frozen=True)
class Certified:
    """The outcome of one guess: its multipliers, and whether its point is the QP's optimum."""
    lam: np.ndarray  # one per row of the working set, in its order
    working: np.ndarray  # row indices held as equalities
    optimal: bool
    violated: np.ndarray  # rows outside the working set that the point breaks
    released: np.ndarray  # rows of the working set whose multiplier is negative
    gap: np.ndarray  # A z - b at the point, every row (0 on the working set)


class ActiveSetQp:
    """The fixed parts of min 1/2 z'Hz + c'z, A z >= b: H^-1, A H^-1 and A H^-1 A', computed once.

    One QP at a time: ``start`` takes its c and b, then ``certify`` tests working sets and
    ``point`` gives the solution of one. With the rows' gaps at z_free kept, a guess costs a
    |W| x |W| Cholesky solve and one product with A H^-1 A_W' (no product with A itself)."""

    def __init__(self, H: np.ndarray, A: np.ndarray, H_inv: np.ndarray | None = None):
        self.A = np.ascontiguousarray(A)
        self.H_inv = np.linalg.inv(H) if H_inv is None else H_inv
        self._AH_inv = self.A @ self.H_inv  # row i: a_i' H^-1
        S = self._AH_inv @ self.A.T  # (A H^-1 A')_ij = a_i' H^-1 a_j
        self._S = (S + S.T) / 2  # symmetric to the bit, so its rows serve as its columns
        # 1 / ||a_i||_{H^-1}: a row's gap times this is its distance in the dual method's metric
        diagonal = np.diag(self._S)
        self._row_scale = np.where(diagonal > 0.0, 1.0 / np.sqrt(np.maximum(diagonal, 1e-300)), 0.0)
        self._z_free = np.zeros(self.A.shape[1])
        self._gap = np.zeros(self.A.shape[0])
        self.dual_steps = 0  # the last dual_solve's steps (a row joined or left), for the bench

    def start(self, z_free: np.ndarray, b: np.ndarray | None = None, gap: np.ndarray | None = None) -> np.ndarray:
        """A new QP: its minimiser without constraints (-H^-1 c) and b, or instead of b the rows' gaps at
        z_free when the caller has them (mpc.py: an affine map of the cycle's inputs). Returns each row's
        gap there, A z_free - b."""
        self._z_free = z_free
        self._gap = self.A @ z_free - b if gap is None else gap
        return self._gap

    def certify(self, working: np.ndarray) -> Certified | None:
        """The KKT point of ``working`` (sorted row indices) held as equalities, tested against every
        row; None when the working set's rows are linearly dependent (no unique multipliers: not a
        usable guess) or the point is not finite."""
        if working.size > self.A.shape[1]:
            return None  # more rows than variables: dependent
        if working.size == 0:
            lam, gap = np.zeros(0), self._gap.copy()
        else:
            S_w = self._S.take(working, axis=0)  # rows W of the symmetric S: its columns W, read contiguously
            # A_W H^-1 A_W' is positive definite exactly when A_W has full row rank: Cholesky says which
            _, lam, info = dposv(S_w.take(working, axis=1), -self._gap.take(working), lower=True)
            if info != 0:
                return None
            gap = self._gap + lam @ S_w  # A z - b at z = z_free + H^-1 A_W' lam
            gap[working] = 0.0  # held: what is left there is rounding
        if not math.isfinite(_SUM(gap) + _SUM(lam)):  # NaN or inf anywhere (a sum is cheaper than isfinite().all())
            return None
        violated = (gap < -CERTIFY_TOL).nonzero()[0]  # np.flatnonzero's Python wrapper costs ~3 us more
        released = working[lam < -CERTIFY_TOL]
        return Certified(lam=lam, working=working, optimal=violated.size == 0 and released.size == 0,
                         violated=violated, released=released, gap=gap)

    def affine_kkt(self, working: np.ndarray, z_free: np.ndarray, gap: np.ndarray):
        """``working``'s KKT point, multipliers and rows' gaps as maps of the inputs, when z_free and the
        gaps there are themselves maps (columns: one per input, the constant last). The same equations as
        certify(), solved for every column at once: (z, lam, gap) as matrices, or None when the working
        set's rows are dependent. Between cycles this pays for a cycle that then needs one product."""
        S_w = self._S.take(working, axis=0)
        _, lam, info = dposv(S_w.take(working, axis=1), -gap.take(working, axis=0), lower=True)
        if info != 0:
            return None
        gap_w = gap + S_w.T @ lam
        gap_w[working] = 0.0  # held: exactly, whatever the inputs
        return z_free + self._AH_inv.take(working, axis=0).T @ lam, lam, gap_w

    def exact_point(self, working: np.ndarray) -> np.ndarray | None:
        """z of ``working`` as certify() and point() make it (the same system and sums: the same bits), without
        certify()'s test, for a set that has passed it already (a kept map's); None when its rows are dependent."""
        _, lam, info = dposv(self._S.take(working, axis=0).take(working, axis=1), -self._gap.take(working), lower=True)
        if info != 0:
            return None
        return self._z_free + self._AH_inv.take(working, axis=0).T @ lam

    def point(self, cert: Certified) -> np.ndarray:
        """z of a certified working set: z_free + H^-1 A_W' lam."""
        if cert.working.size == 0:
            return self._z_free.copy()
        return self._z_free + self._AH_inv.take(cert.working, axis=0).T @ cert.lam

    def _dual_direction(self, working: list, p: int) -> tuple[np.ndarray, np.ndarray] | None:
        """Per unit of row p's multiplier: how far W's multipliers fall (e = S_WW^-1 S_Wp, d lam_W = -e)
        and how every row's gap moves; None when S_WW is not positive definite."""
        rows = self._S.take(working, axis=0)  # S is symmetric: these rows are also its columns W
        _, e, info = dposv(rows.take(working, axis=1), rows[:, p], lower=True)
        if info != 0:
            return None
        return e, self._S[p] - e @ rows

    def dual_solve(self, start: "Certified | np.ndarray", max_steps: int = 0) -> Certified | None:
        """The QP's optimum by the dual active-set method, warm-started from ``start`` (a working set, or
        certify()'s outcome for one); None when it does not end within ``max_steps`` (0: DUAL_STEPS).

        Goldfarb and Idnani's method ("A numerically stable dual method for solving strictly convex
        quadratic programs", Math. Programming 27, 1983, 1-33), written on the multipliers: every
        iterate is the KKT point of a working set W with lam >= 0 (dual feasible). The most violated
        row p (its gap over the row's norm in H^-1's metric) joins by raising its multiplier while
        W's rows stay held (d lam_W = -S_WW^-1 S_Wp); a row of W whose multiplier reaches zero first
        leaves (a partial step), and p goes on rising. The dual objective grows with every step, so
        no working set comes back, and the method ends at the QP's optimum. The start is ``start``
        less its rows with a negative multiplier (again until none has one). The answer is
        certify()'s for the last working set, the same test a guess passes."""
        cert = start if isinstance(start, Certified) else self.certify(start)
        while cert is not None and cert.released.size:  # the released rows are those with lam < -CERTIFY_TOL
            cert = self.certify(cert.working[cert.lam >= -CERTIFY_TOL])
        if cert is None:
            cert = self.certify(np.zeros(0, dtype=int))
        self.dual_steps = 0
        if cert is None or cert.optimal:
            return cert
        S, scale, steps, limit = self._S, self._row_scale, 0, max_steps or DUAL_STEPS
        working, lam, gap = cert.working.tolist(), cert.lam, cert.gap.copy()
        while True:
            p = int((gap * scale).argmin())  # the row most violated in H^-1's metric: fewer steps (measured)
            if gap[p] >= -0.1 * CERTIFY_TOL:
                break
            lam_p = 0.0
            while True:  # p's multiplier rises until its row is held; rows of W may leave on the way
                steps += 1
                if steps > limit:
                    return None
                step = self._dual_direction(working, p) if working else (lam, S[p])
                if step is None:
                    return None
                e, d_gap = step
                full = -gap[p] / d_gap[p] if d_gap[p] > 1e-12 * S[p, p] else math.inf
                falling = (e > 0.0).nonzero()[0]
                partial, leaving = math.inf, -1
                if falling.size:
                    ratios = lam[falling] / e[falling]
                    k = int(ratios.argmin())
                    partial, leaving = float(ratios[k]), int(falling[k])
                t = min(full, partial)
                if not math.isfinite(t):
                    return None  # no multipliers meet row p: the QP has no feasible point
                gap = gap + t * d_gap
                lam = lam - t * e
                lam_p += t
                if full <= partial:
                    working.append(p)
                    lam = np.concatenate([lam, [lam_p]])
                    gap[p] = 0.0  # held: what is left there is rounding
                    break
                del working[leaving]  # a partial step: the row leaves W, p's multiplier so far is kept
                lam = np.concatenate((lam[:leaving], lam[leaving + 1:]))  # np.delete's wrapper: ~5 us
        self.dual_steps = steps
        final = self.certify(np.array(sorted(working), dtype=int))
        return final if final is not None and final.optimal else None
