"""The discrete algebraic Riccati equation by doubling, fast enough to re-solve inside a cycle.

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
radius. scipy's QZ method costs 10-20 ms on the 8-state observer; this costs tens of
microseconds a step, and the successive linearisation (controller.py) solves two of these
equations within a cycle. Build-time designs keep scipy's; tests/control compare the two.
"""

from __future__ import annotations

import numpy as np

MAX_STEPS = 60  # 2^60 doublings: far beyond any closed loop with a pole inside the unit circle


STEPS_PER_SLICE = 8  # doubling steps between two yields of dare_stages: the 8-state observer needs 7 (about 0.8 ms)


def solve_dare(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, rtol: float = 1e-13) -> np.ndarray:
    """The stabilising solution X; raises np.linalg.LinAlgError when the doubling does not converge."""
    stages = dare_stages(A, B, Q, R, rtol)
    while True:
        try:
            next(stages)
        except StopIteration as done:
            return done.value


def dare_stages(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray, rtol: float = 1e-13):
    """solve_dare as a generator: it yields every STEPS_PER_SLICE doubling steps and returns X, so a
    caller can spread one solution over several control cycles."""
    n = A.shape[0]
    eye = np.eye(n)
    Ak = np.array(A, dtype=float)
    Gk = B @ np.linalg.solve(R, B.T)
    Hk = np.array(Q, dtype=float)
    for step in range(1, MAX_STEPS + 1):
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
        if step % STEPS_PER_SLICE == 0:
            yield
    raise np.linalg.LinAlgError("the Riccati doubling did not converge (no stabilising solution?)")
