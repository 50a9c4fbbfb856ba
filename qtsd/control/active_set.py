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

from dataclasses import dataclass

import numpy as np
from scipy.linalg.lapack import dposv  # LAPACK's Cholesky solve, without scipy.linalg.solve's checks (~10 us)

# Rounding in a 24-variable KKT solve stays near 1e-13 (mm, ml/s, and the cost's gradient in the
# same units); a row violated or a multiplier negative by more than this is a wrong guess.
CERTIFY_TOL = 1e-9


@dataclass(frozen=True)
class Certified:
    """The outcome of one guess: the point, its multipliers, and whether it is the QP's optimum."""
    z: np.ndarray
    lam: np.ndarray  # one per row of the working set, in its order
    working: np.ndarray  # row indices held as equalities
    optimal: bool
    violated: np.ndarray  # rows outside the working set that z breaks
    released: np.ndarray  # rows of the working set whose multiplier is negative


class ActiveSetQp:
    """The fixed parts of min 1/2 z'Hz + c'z, A z >= b: H^-1 and A H^-1, computed once."""

    def __init__(self, H: np.ndarray, A: np.ndarray, H_inv: np.ndarray | None = None):
        self.A = np.ascontiguousarray(A)
        self.H_inv = np.linalg.inv(H) if H_inv is None else H_inv
        self._AH_inv = self.A @ self.H_inv  # row i: a_i' H^-1

    def free_optimum(self, c: np.ndarray) -> np.ndarray:
        """The minimiser without any constraint, -H^-1 c."""
        return -(self.H_inv @ c)

    def certify(self, z_free: np.ndarray, b: np.ndarray, working: np.ndarray) -> Certified | None:
        """The KKT point of ``working`` held as equalities, tested against every row; None when the
        working set's rows are linearly dependent (no unique multipliers: not a usable guess)."""
        if working.size > self.A.shape[1]:
            return None  # more rows than variables: dependent
        if working.size:
            AH, A_w = self._AH_inv.take(working, axis=0), self.A.take(working, axis=0)
            # A_W H^-1 A_W' is positive definite exactly when A_W has full row rank: Cholesky says which
            _, lam, info = dposv(AH @ A_w.T, b.take(working) - A_w @ z_free, lower=True)
            if info != 0 or not np.all(np.isfinite(lam)):
                return None
            z = z_free + AH.T @ lam
        else:
            lam, z = np.zeros(0), z_free
        residual = self.A @ z - b
        residual[working] = 0.0  # held: what is left there is rounding
        violated = np.flatnonzero(~(residual >= -CERTIFY_TOL))  # NaN counts as violated
        released = working[lam < -CERTIFY_TOL]
        return Certified(z=z, lam=lam, working=working, optimal=violated.size == 0 and released.size == 0,
                         violated=violated, released=released)
