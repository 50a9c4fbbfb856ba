"""The dual active-set method (active_set.py, ActiveSetQp.dual_solve) ends at the QP's optimum.

Optimality is checked here against the KKT conditions of the QP itself, computed from H, c, A and b
with numpy and nothing of the code under test (Nocedal & Wright, Numerical Optimization, 2nd ed.,
Theorem 16.4: for a strictly convex QP, z is the unique optimum exactly when H z + c = A_W' lam with
lam >= 0 on the rows W held as equalities and A z >= b on every row), and against PIQP's solution
of the same QP. The QPs are random and strictly convex, with more rows than variables and many of
them active, started from every kind of working set the MPC hands over: empty, the optimum's own, one
with rows whose multipliers are negative, and one with more rows than variables.
"""

import numpy as np
import piqp
import pytest

from qtsd.control.active_set import ActiveSetQp


def random_qp(rng, n: int, m: int):
    """min 1/2 z'Hz + c'z, A z >= b: H positive definite, and a feasible point z0 with about half the
    rows tight at it or broken by the unconstrained optimum."""
    L = rng.normal(size=(n, n))
    H = L @ L.T + n * 0.1 * np.eye(n)
    A = rng.normal(size=(m, n))
    z0 = rng.normal(size=n)
    b = A @ z0 - rng.exponential(0.5, m) * (rng.random(m) < 0.5)
    c = rng.normal(size=n) * 5.0
    return H, c, A, b


def kkt_residuals(H, c, A, b, z, working, lam):
    """Stationarity, the least multiplier, and the worst row: the optimum's conditions, from the QP's data."""
    stationarity = np.abs(H @ z + c - A[working].T @ lam).max() if working.size else np.abs(H @ z + c).max()
    return stationarity, (lam.min() if lam.size else 0.0), (A @ z - b).min()


def piqp_solution(H, c, A, b):
    solver = piqp.DenseSolver()
    s = solver.settings
    s.verbose = False
    s.eps_abs = s.eps_rel = 1e-11
    m = A.shape[0]
    solver.setup(H, c, None, None, A, b, np.full(m, np.inf), None, None)
    assert solver.solve() == piqp.PIQP_SOLVED
    return solver.result.x.copy()


def solve_from(H, c, A, b, start):
    qp = ActiveSetQp(H, A)
    z_free = -np.linalg.solve(H, c)
    qp.start(z_free, b)
    cert = qp.dual_solve(np.asarray(start, dtype=int), max_steps=20 * A.shape[0])  # the MPC's cap is its budget
    assert cert is not None and cert.optimal
    return qp.point(cert), cert


@pytest.mark.parametrize("seed", range(40))
def test_the_dual_method_meets_the_kkt_conditions_and_piqp_from_any_start(seed):
    rng = np.random.default_rng(seed)
    n, m = int(rng.integers(4, 25)), int(rng.integers(10, 80))
    H, c, A, b = random_qp(rng, n, m)
    reference = piqp_solution(H, c, A, b)
    active = np.flatnonzero(A @ reference - b < 1e-7)
    starts = {
        "empty": [],
        "the optimum's rows": active,
        "rows at random": np.sort(rng.choice(m, size=min(n // 2, m), replace=False)),
        "more rows than variables": np.arange(min(n + 3, m)),
    }
    points = []
    for name, start in starts.items():
        z, cert = solve_from(H, c, A, b, start)
        stationarity, least_lam, worst_row = kkt_residuals(H, c, A, b, z, cert.working, cert.lam)
        scale = 1.0 + np.abs(c).max() + np.abs(b).max()
        assert stationarity < 1e-9 * scale, name
        assert least_lam > -1e-9 * scale and worst_row > -1e-9 * scale, name
        np.testing.assert_allclose(z, reference, atol=1e-6, err_msg=name)
        points.append(z)
    for z in points[1:]:  # one optimum, whatever the start
        np.testing.assert_allclose(z, points[0], rtol=0, atol=1e-9)


def test_a_start_at_the_optimum_takes_no_step():
    rng = np.random.default_rng(3)
    H, c, A, b = random_qp(rng, 10, 40)
    _, cert = solve_from(H, c, A, b, [])
    qp = ActiveSetQp(H, A)
    qp.start(-np.linalg.solve(H, c), b)
    assert qp.dual_solve(cert.working).optimal and qp.dual_steps == 0


def test_an_infeasible_qp_gives_no_answer():
    # z_0 >= 1 and -z_0 >= 0 (z_0 <= 0): no point meets both
    H, c = np.eye(2), np.zeros(2)
    A = np.array([[1.0, 0.0], [-1.0, 0.0]])
    b = np.array([1.0, 0.0])
    qp = ActiveSetQp(H, A)
    qp.start(np.zeros(2), b)
    assert qp.dual_solve(np.zeros(0, dtype=int)) is None
