"""The discrete algebraic Riccati equation by doubling, fast enough to re-solve between two cycles.

X = A'XA - A'XB (R + B'XB)^-1 B'XA + Q, the same equation as scipy.linalg.solve_discrete_are,
solved by the structure-preserving doubling algorithm (Chu, Fan, Lin and Wang, "Structure-
preserving algorithms for periodic discrete-time algebraic Riccati equations", Int. J. Control
77(8), 2004; E. K.-W. Chu et al., "A structure-preserving doubling algorithm for continuous-
time algebraic Riccati equations", Linear Algebra Appl. 396, 2005, sec. 1):

    A_0 = A, G_0 = B R^-1 B', H_0 = Q
    W = I + G_k H_k
    A_k+1 = A_k W^-1 A_k,  G_k+1 = G_k + A_k W^-1 G_k A_k',  H_k+1 = H_k + A_k' H_k W^-1 A_k

H_k converges quadratically to the stabilising X when (A, B) is stabilisable and (Q^1/2, A)
detectable: after k steps the error shrinks like rho^(2^(k+1)), rho the closed loop's spectral
radius. scipy's QZ method costs 10-20 ms on the 8-state observer; this costs about 0.1 ms a
step (7 steps there), and the successive linearisation (controller.py) solves two of these
equations between two cycles. Build-time designs keep scipy's; tests/control compare the two.
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import solve_discrete_are

MAX_STEPS = 60  # 2^60 doublings: far beyond any closed loop with a pole inside the unit circle
KEPT_SOLUTIONS = 64  # scipy's solutions kept per process (a campaign's designs: about 1 kB each)
_kept: dict[tuple, np.ndarray] = {}


def scipy_dare(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray) -> np.ndarray:
    """scipy.linalg.solve_discrete_are(A, B, Q, R), kept per exact arguments: a process that designs the
    same controller again (a campaign's worker, a bench, the tests) gets the very solution again, a copy,
    without scipy's QZ method (about 1.5 ms of a dry run's 6 ms set-up, two solutions a design). The key is
    each argument's values, shape and layout, so only a call scipy would answer the same hits; what it
    refuses (LinAlgError, ValueError) is raised every time."""
    key = tuple((a.shape, a.strides, a.dtype.str, a.tobytes()) for a in map(np.asarray, (A, B, Q, R)))
    solution = _kept.get(key)
    if solution is None:
        solution = solve_discrete_are(A, B, Q, R)
        if len(_kept) >= KEPT_SOLUTIONS:
            del _kept[next(iter(_kept))]  # the oldest
        _kept[key] = solution
    return solution.copy()


def solve_dare(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, rtol: float = 1e-13) -> np.ndarray:
    """The stabilising solution X; raises np.linalg.LinAlgError when the doubling does not converge."""
    n = A.shape[0]
    eye = np.eye(n)
    Ak = np.array(A, dtype=float)
    Gk = B @ np.linalg.solve(R, B.T)
    Hk = np.array(Q, dtype=float)
    for _ in range(MAX_STEPS):
        with np.errstate(over="ignore", invalid="ignore"):  # a diverging doubling is refused below
            W_inv = np.linalg.inv(eye + Gk @ Hk)
            WA = W_inv @ Ak
            H_next = Hk + Ak.T @ (Hk @ WA)
            Gk = Gk + Ak @ (W_inv @ Gk) @ Ak.T
            Ak = Ak @ WA
            change = float(np.max(np.abs(H_next - Hk)))
            size = float(np.max(np.abs(H_next)))
        Hk = H_next
        if not (np.isfinite(change) and np.isfinite(size)):
            break
        if change <= rtol * max(1.0, size):
            return (Hk + Hk.T) / 2
    raise np.linalg.LinAlgError("the Riccati doubling did not converge (no stabilising solution?)")
