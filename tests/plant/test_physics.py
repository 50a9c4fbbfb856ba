"""qtsd.plant.physics: eq. (1), its steady state (5), the corrected linear model (9) and its ZOH.

Expected values come from ERRATA.md's numbers, from the orifice law worked
out by hand, or from an independent computation in the test (finite
differences of eq. (1), scipy's own ZOH, a matrix-exponential series).
"""

import math

import numpy as np
import pytest

from qtsd.plant.physics import (
    TankParameters,
    discretise,
    flows_for_setpoint,
    integrate,
    level_derivatives,
    linearise,
    steady_state_levels,
)

G = 9.8
AREA = 0.0033
A1_HOLE, A2_HOLE, A3_HOLE, A4_HOLE = 8.5e-6, 6.0e-6, 8.5e-6, 6.7e-6
TABLE_I = TankParameters(
    tank_areas_m2=(AREA,) * 4,
    outlet_areas_m2=(A1_HOLE, A2_HOLE, A3_HOLE, A4_HOLE),
    gamma_a=0.25,
    gamma_b=0.25,
    gravity_m_s2=G,
    tank_height_m=0.20,
)
Q0 = np.array([8.33e-6, 7.5e-6])  # eq. (10)
PLANT = TABLE_I.with_changes(gamma_a=0.40, gamma_b=0.35)  # Table II's plant


def orifice(dh):
    """a-free orifice velocity sign(dh) sqrt(2 g |dh|), by hand."""
    return math.copysign(math.sqrt(2 * G * abs(dh)), dh)


# --- eq. (5) ---------------------------------------------------------------


def test_steady_state_at_table_i_matches_errata_numbers():
    h = steady_state_levels(Q0, TABLE_I)
    # ERRATA.md: (0.1211, 0.0935, 0.0899, 0.0675) m, given to 4 decimals.
    assert h == pytest.approx([0.1211, 0.0935, 0.0899, 0.0675], abs=6e-5)
    assert max(abs(v) for v in level_derivatives(h, Q0, TABLE_I)) < 1e-12


def test_steady_state_is_not_the_printed_operating_point():
    # ERRATA.md: eq. (10)'s h = (0.166, 0.115, 0.099, 0.058) does not follow from Table I.
    h = steady_state_levels(Q0, TABLE_I)
    assert abs(h[0] - 0.166) > 0.03 and abs(h[1] - 0.115) > 0.01


@pytest.mark.parametrize(
    "gamma_a, gamma_b, flows",
    [
        (0.25, 0.25, (8.33e-6, 7.5e-6)),
        (0.40, 0.35, (6.0e-6, 11.0e-6)),
        (0.10, 0.20, (8.0e-6, 5.0e-6)),
        (0.70, 0.60, (7.0e-6, 9.0e-6)),  # gamma_a + gamma_b > 1: still invertible
    ],
)
def test_flows_for_setpoint_inverts_eq5(gamma_a, gamma_b, flows):
    p = TABLE_I.with_changes(gamma_a=gamma_a, gamma_b=gamma_b)
    h = steady_state_levels(flows, p)
    assert np.all(h < p.tank_height_m)  # a real steady state, no overflow
    q, levels = flows_for_setpoint(h[1], h[3], p)
    assert q == pytest.approx(flows, rel=1e-9)
    assert levels == pytest.approx(h, rel=1e-9)
    # And it really is a steady state of eq. (1): the levels do not move.
    assert max(abs(v) for v in level_derivatives(levels, q, p)) < 1e-12
    assert integrate(levels, q, p, 100.0) == pytest.approx(levels, abs=1e-9)


@pytest.mark.parametrize("gamma_a, gamma_b", [(0.5, 0.5), (0.3, 0.7)])
def test_flows_for_setpoint_refuses_a_singular_split(gamma_a, gamma_b):
    with pytest.raises(ValueError, match="gamma_a \\+ gamma_b = 1"):
        flows_for_setpoint(0.09, 0.07, TABLE_I.with_changes(gamma_a=gamma_a, gamma_b=gamma_b))


# --- eq. (1): reverse flow, empty tanks --------------------------------------


def test_reverse_flow_fills_the_upper_tank_with_pumps_off():
    h = (0.02, 0.10, 0.03, 0.08)  # h2 > h1 and h4 > h3
    d = level_derivatives(h, (0.0, 0.0), TABLE_I)
    q12 = A1_HOLE * orifice(0.02 - 0.10)  # negative: T2 -> T1
    q34 = A3_HOLE * orifice(0.03 - 0.08)
    expected = (
        -q12 / AREA,
        (q12 - A2_HOLE * orifice(0.10)) / AREA,
        -q34 / AREA,
        (q34 - A4_HOLE * orifice(0.08)) / AREA,
    )
    assert d == pytest.approx(expected, rel=1e-12)
    assert d[0] > 0 and d[2] > 0


def test_reverse_flow_into_an_empty_tank_gives_no_nan():
    start = (0.0, 0.12, 0.0, 0.10)
    h = integrate(start, (0.0, 0.0), TABLE_I, 60.0)
    assert all(math.isfinite(v) for v in h)
    assert h[0] > 0.005 and h[2] > 0.005  # the empty tanks fill from their neighbours
    assert sum(h) < sum(start)  # with the pumps off, water only leaves


def test_empty_tanks_have_no_outflow():
    assert level_derivatives((0.0,) * 4, (0.0, 0.0), TABLE_I) == (0.0, 0.0, 0.0, 0.0)
    # With the pumps on, empty tanks only receive their share of the pumps.
    q1, q2 = 6e-6, 9e-6
    d = level_derivatives((0.0,) * 4, (q1, q2), TABLE_I)
    assert d == pytest.approx((0.75 * q1 / AREA, 0.25 * q2 / AREA, 0.75 * q2 / AREA, 0.25 * q1 / AREA), rel=1e-12)


# --- eq. (9), corrected -----------------------------------------------------


def jacobian_fd(levels, flows, p, dh=1e-6, dq=1e-9):
    """Central finite differences of eq. (1) w.r.t. the levels and the flows."""
    levels, flows = np.asarray(levels, float), np.asarray(flows, float)
    J_h = np.zeros((4, 4))
    for j in range(4):
        e = np.zeros(4)
        e[j] = dh
        J_h[:, j] = (np.array(level_derivatives(levels + e, flows, p))
                     - np.array(level_derivatives(levels - e, flows, p))) / (2 * dh)
    J_q = np.zeros((4, 2))
    for j in range(2):
        e = np.zeros(2)
        e[j] = dq
        J_q[:, j] = (np.array(level_derivatives(levels, flows + e, p))
                     - np.array(level_derivatives(levels, flows - e, p))) / (2 * dq)
    return J_h, J_q


@pytest.mark.parametrize("p, flows", [(TABLE_I, (8.33e-6, 7.5e-6)), (PLANT, (6.0e-6, 11.0e-6))])
def test_linearise_matches_finite_difference_jacobian(p, flows):
    h0 = steady_state_levels(flows, p)
    A, B = linearise(h0, p)
    J_h, J_q = jacobian_fd(h0, flows, p)
    np.testing.assert_allclose(A, J_h, rtol=1e-6, atol=1e-9 * np.abs(J_h).max())
    np.testing.assert_allclose(B, J_q, rtol=1e-6, atol=1e-9 * np.abs(J_q).max())


def test_printed_row_2_of_eq9_is_not_the_linearisation():
    h0 = steady_state_levels(Q0, TABLE_I)
    tau1 = AREA / A1_HOLE * math.sqrt(2 * (h0[0] - h0[1]) / G)  # eq. (8)
    tau2 = AREA / A2_HOLE * math.sqrt(2 * h0[1] / G)
    A, _ = linearise(h0, TABLE_I)
    J_h, _ = jacobian_fd(h0, Q0, TABLE_I)
    printed = np.array([1 / tau1, -1 / tau2, 1 / tau1, 0.0])  # first four of the five printed entries
    errata = np.array([1 / tau1, -1 / tau2 - 1 / tau1, 0.0, 0.0])
    assert not np.allclose(J_h[1], printed, rtol=1e-3)
    np.testing.assert_allclose(J_h[1], errata, rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(A[1], errata, rtol=1e-12, atol=1e-15)


# --- exact ZOH --------------------------------------------------------------


def zoh_series(A, B, T, terms=40):
    """Phi = sum (A T)^k / k!, Gamma = sum A^k T^(k+1) / (k+1)! B."""
    n = A.shape[0]
    phi, gam, term = np.zeros((n, n)), np.zeros((n, n)), np.eye(n)
    for k in range(terms):
        phi += term
        gam += term * T / (k + 1)
        term = term @ A * T / (k + 1)
    return phi, gam @ B


@pytest.mark.parametrize("period_s", [1.0, 4.0])
def test_discretise_is_exact_zoh(period_s):
    from scipy.signal import cont2discrete

    A, B = linearise(steady_state_levels(Q0, TABLE_I), TABLE_I)
    Ad, Bd = discretise(A, B, period_s)
    Ad_ref, Bd_ref, *_ = cont2discrete((A, B, np.eye(4), np.zeros((4, 2))), period_s, method="zoh")
    np.testing.assert_allclose(Ad, Ad_ref, rtol=1e-10, atol=1e-13)
    np.testing.assert_allclose(Bd, Bd_ref, rtol=1e-10, atol=1e-9)
    phi, gam = zoh_series(A, B, period_s)
    np.testing.assert_allclose(Ad, phi, rtol=1e-10, atol=1e-13)
    np.testing.assert_allclose(Bd, gam, rtol=1e-10, atol=1e-9)


def test_discretise_at_printed_point_gives_errata_numbers_not_eq11():
    A, B = linearise((0.166, 0.115, 0.099, 0.058), TABLE_I)
    Ad, Bd = discretise(A, B, 1.0)
    assert Ad[0, 0] == pytest.approx(0.9754, abs=1e-4)  # printed 0.9815
    assert Ad[0, 1] == pytest.approx(0.0245, abs=1e-4)  # printed 0.0184
    # The printed B of (11) agrees to about 1 % on its large entries.
    assert [Bd[0, 0], Bd[1, 1], Bd[2, 1], Bd[3, 0]] == pytest.approx([225.2, 74.65, 224.9, 74.23], rel=0.015)


def test_small_step_response_matches_the_discrete_linear_model():
    period = 4.0
    h0 = steady_state_levels(Q0, TABLE_I)
    Ad, Bd = discretise(*linearise(h0, TABLE_I), period)
    dq = Q0 * np.array([0.015, -0.015])
    h, x = h0.copy(), np.zeros(4)
    worst, largest = 0.0, 0.0
    for _ in range(50):  # 200 s
        h = np.array(integrate(h, Q0 + dq, TABLE_I, period))
        x = Ad @ x + Bd @ dq
        worst = max(worst, np.abs(h - h0 - x).max())
        largest = max(largest, np.abs(h - h0).max())
    assert largest > 1e-3  # the step moves the levels by more than a millimetre
    assert worst < 0.02 * largest


# --- integrate: the tank floor and top ----------------------------------------


def test_integrate_overflows_at_the_tank_top():
    h = integrate((0.15,) * 4, (30e-6, 30e-6), TABLE_I, 600.0)
    assert all(0.0 <= v <= TABLE_I.tank_height_m for v in h)
    assert h[0] == TABLE_I.tank_height_m  # T1 gets 75 % of 30 ml/s: it overflows


def test_integrate_drains_to_empty_and_not_below():
    h = integrate((0.05, 0.03, 0.04, 0.02), (0.0, 0.0), TABLE_I, 3000.0)
    assert all(math.isfinite(v) and v >= 0.0 for v in h)
    assert max(h) < 1e-3
