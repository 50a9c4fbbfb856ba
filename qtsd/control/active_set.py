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
otherwise. Pure numpy, no I/O, no clock.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg.lapack import dposv  # LAPACK's Cholesky solve, without scipy.linalg.solve's checks (~10 us)

# Rounding in a 24-variable KKT solve stays near 1e-13 (mm, ml/s, and the cost's gradient in the
# same units); a row violated or a multiplier negative by more than this is a wrong guess.
CERTIFY_TOL = 1e-9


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
        self._S = self._AH_inv @ self.A.T  # (A H^-1 A')_ij = a_i' H^-1 a_j
        self._z_free = np.zeros(self.A.shape[1])
        self._gap = np.zeros(self.A.shape[0])

    def start(self, z_free: np.ndarray, b: np.ndarray) -> np.ndarray:
        """A new QP: its minimiser without constraints (-H^-1 c) and b. Returns each row's gap there, A z_free - b."""
        self._z_free = z_free
        self._gap = self.A @ z_free - b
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
            S_w = self._S.take(working, axis=1)
            # A_W H^-1 A_W' is positive definite exactly when A_W has full row rank: Cholesky says which
            _, lam, info = dposv(S_w.take(working, axis=0), -self._gap.take(working), lower=True)
            if info != 0:
                return None
            gap = self._gap + S_w @ lam  # A z - b at z = z_free + H^-1 A_W' lam
            gap[working] = 0.0  # held: what is left there is rounding
        if not math.isfinite(gap.sum() + lam.sum()):  # NaN or inf anywhere (a sum is cheaper than isfinite().all())
            return None
        violated = np.flatnonzero(gap < -CERTIFY_TOL)
        released = working[lam < -CERTIFY_TOL]
        return Certified(lam=lam, working=working, optimal=violated.size == 0 and released.size == 0,
                         violated=violated, released=released, gap=gap)

    def point(self, cert: Certified) -> np.ndarray:
        """z of a certified working set: z_free + H^-1 A_W' lam."""
        if cert.working.size == 0:
            return self._z_free.copy()
        return self._z_free + self._AH_inv.take(cert.working, axis=0).T @ cert.lam
