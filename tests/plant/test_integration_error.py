"""The simulated plant's integrator (RK4: 0.5 s steps near a kink, the floor or the top, 2 s elsewhere)
against a tight reference integrator.

The reference is scipy's DOP853 (solve_ivp, rtol 1e-10) on eq. (1) written out here from the paper and
ERRATA.md (reverse flow between the coupled tanks), with the simulator's documented laminar band
(LAMINAR_BAND_M, the straight line through zero below 0.1 mm) and its documented floor and top: a
full tank overflows, an empty one holds nothing. The bounds checked are those docs/performance.md
states for the levels.
"""

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from qtsd.plant import physics
from qtsd.plant.physics import LAMINAR_BAND_M, TankParameters, flows_for_setpoint, integrate, level_rates

G = 9.8
TOP_M = 0.20
PLANT = TankParameters(tank_areas_m2=(0.0033,) * 4, outlet_areas_m2=(8.5e-6, 6.0e-6, 8.5e-6, 6.7e-6),
                       gamma_a=0.40, gamma_b=0.35, gravity_m_s2=G, tank_height_m=TOP_M)  # Tables I and II
PERIOD_S = 4.0
LEVELS_M = (0.02, 0.19)  # the default level limits (qtsd.config)
FLOWS_M3S = (4.15e-6, 13.85e-6)  # the default flow limits
PUMP_MAX_M3S = 30e-6  # beyond any flow limit: the whole range the pumps can give


def _velocity(dh):
    """sign(dh) sqrt(2 g |dh|), a straight line through zero inside the laminar band."""
    if abs(dh) < LAMINAR_BAND_M:
        return dh * math.sqrt(2 * G / LAMINAR_BAND_M)
    return math.copysign(math.sqrt(2 * G * abs(dh)), dh)


def _reference(levels_m, flows_m3s, duration_s):
    A = PLANT.tank_areas_m2[0]
    a1, a2, a3, a4 = PLANT.outlet_areas_m2
    q1, q2 = flows_m3s

    def rates(_t, h):
        h = [min(max(x, 0.0), TOP_M) for x in h]
        q12, q34 = a1 * _velocity(h[0] - h[1]), a3 * _velocity(h[2] - h[3])
        r = [((1 - PLANT.gamma_a) * q1 - q12) / A, (PLANT.gamma_b * q2 + q12 - a2 * _velocity(h[1])) / A,
             ((1 - PLANT.gamma_b) * q2 - q34) / A, (PLANT.gamma_a * q1 + q34 - a4 * _velocity(h[3])) / A]
        # A full tank overflows (its level stays at the top); an empty one cannot go below its floor.
        return [0.0 if (x >= TOP_M and v > 0) or (x <= 0.0 and v < 0) else v for x, v in zip(h, r)]

    sol = solve_ivp(rates, (0.0, duration_s), list(levels_m), method="DOP853", rtol=1e-10, atol=1e-13)
    assert sol.success
    return np.clip(sol.y[:, -1], 0.0, TOP_M)


def _worst_error_m(states, duration_s=PERIOD_S):
    return max(float(np.abs(np.array(integrate(h, q, PLANT, duration_s)) - _reference(h, q, duration_s)).max())
               for h, q in states)


def _states(rng, n, levels, flows):
    return [(rng.uniform(*levels, 4).tolist(), rng.uniform(*flows, 2).tolist()) for _ in range(n)]


def _near_operating_points(rng, n):
    """Levels 2 mm about steady states of setpoints within the limits, flows 20 % about theirs."""
    states = []
    while len(states) < n:
        q, h = flows_for_setpoint(*rng.uniform(0.03, 0.15, 2), PLANT)
        h = h + rng.normal(0.0, 0.002, 4)
        if np.all(q >= FLOWS_M3S[0]) and np.all(q <= FLOWS_M3S[1]) and LEVELS_M[0] < h.min() and h.max() < 0.185:
            states.append((h.tolist(), (q * rng.uniform(0.8, 1.2, 2)).tolist()))
    return states


def test_a_period_about_an_operating_point_is_within_a_fifth_of_a_micrometre():
    assert _worst_error_m(_near_operating_points(np.random.default_rng(1), 30)) < 0.2e-6


def test_ten_minutes_about_an_operating_point_stay_within_a_fifth_of_a_micrometre():
    # One call for 600 s: the step is chosen once, from the rates at the start, so most of these take
    # 0.5 s steps; the 4 s periods of a dry run are in the test above.
    assert _worst_error_m(_near_operating_points(np.random.default_rng(3), 5), 600.0) < 0.2e-6


def test_the_2_s_steps_are_taken_about_an_operating_point_and_not_where_levels_meet(monkeypatch):
    # The speed of the dry run's plant rests on the long steps being taken where they are safe; the bounds
    # above on the short ones being taken near a kink.
    taken = []
    monkeypatch.setattr(physics, "_integrate_plain", lambda h, q, p, steps, dt, *leaks: taken.append(dt) or h)
    for h, q in _near_operating_points(np.random.default_rng(5), 10):
        integrate(h, q, PLANT, PERIOD_S)
    assert taken == [2.0] * 10
    taken.clear()
    for h in [(0.1, 0.1, 0.08, 0.05), (0.06, 0.05, 0.05, 0.0), (0.199, 0.15, 0.1, 0.05), (0.06, 0.05, 0.0, 0.04)]:
        integrate(h, (8e-6, 7e-6), PLANT, PERIOD_S)
    assert taken == [0.5] * 4


def test_a_period_anywhere_below_the_top_is_within_40_micrometres():
    # Over the plant's whole range, from empty tanks to 0.18 m and pumps to 30 ml/s: the error is largest
    # where two coupled levels cross within the period (the orifice law's kink at dh = 0).
    rng = np.random.default_rng(2)
    states = _states(rng, 60, (0.0, 0.18), (0.0, PUMP_MAX_M3S))
    states += [((0.0, 0.0, 0.0, 0.0), (30e-6, 30e-6)), ((0.0, 0.12, 0.0, 0.10), (0.0, 0.0)),
               ((0.1, 0.1, 0.08, 0.08), (8e-6, 7e-6)), ((0.05, 0.0, 0.04, 0.0), (0.0, 0.0))]
    assert _worst_error_m(states) < 40e-6


def test_a_period_with_a_tank_at_the_top_is_within_a_third_of_a_millimetre():
    # A tank overflowing: RK4's stages see it above the top for part of a step, so its neighbour's
    # inflow is overstated until the clamp; above level_max_m (0.19 m) the safety layer has tripped.
    states = [((TOP_M, TOP_M, 0.1, 0.05), (7e-6, 28e-6)), ((TOP_M,) * 4, (6e-6, 9.5e-6)),
              ((0.1932, 0.1985, 0.0085, 0.1653), (25.8e-6, 9.2e-6)), ((TOP_M, 0.15, TOP_M, 0.15), (30e-6, 30e-6))]
    assert _worst_error_m(states) < 0.3e-3


@pytest.mark.parametrize("leaks", [(0.0, 0.0, 0.0, 0.0), (0.0, 1e-6, 0.0, 2e-6)])
def test_the_written_out_stages_are_eq_1s_rates_to_the_last_bit(leaks):
    # The common plant's stages are written out for speed; they must be level_rates' f exactly, so that
    # a dry run's levels (and every figure from them) do not move. RK4 on f, by hand, is the reference.
    rng = np.random.default_rng(4)
    for _ in range(200):
        h = rng.uniform(-1e-3, TOP_M + 1e-3, 4).tolist()
        q = rng.uniform(0.0, PUMP_MAX_M3S, 2).tolist()
        f = level_rates(q, PLANT, leaks)
        dt = 0.5
        x = h
        for _ in range(8):
            a = f(*x)
            b = f(*(xi + dt / 2 * ai for xi, ai in zip(x, a)))
            c = f(*(xi + dt / 2 * bi for xi, bi in zip(x, b)))
            d = f(*(xi + dt * ci for xi, ci in zip(x, c)))
            x = [min(max(xi + dt / 6.0 * (ai + 2 * bi + 2 * ci + di), 0.0), TOP_M)
                 for xi, ai, bi, ci, di in zip(x, a, b, c, d)]
        assert list(physics._integrate_plain(h, q, PLANT, 8, dt, leaks[1], leaks[3])) == x


@pytest.mark.parametrize("leaks", [(0.0, 0.0, 0.0, 0.0), (0.0, 1e-6, 0.0, 2e-6)])
def test_a_period_is_rk4_on_eq_1_to_the_last_bit_with_its_first_stage_taken_from_the_step_choice(leaks, monkeypatch):
    # integrate hands _integrate_plain the rates it chose the step by as the first stage: the levels must be
    # those of RK4 on level_rates' f from scratch (_integrate_general), at the step integrate chose.
    chosen = []
    plain = physics._integrate_plain

    def spy(h, q, p, steps, dt, *rest):
        chosen.append((steps, dt))
        return plain(h, q, p, steps, dt, *rest)

    monkeypatch.setattr(physics, "_integrate_plain", spy)
    rng = np.random.default_rng(6)
    states = _near_operating_points(rng, 40) + _states(rng, 160, (-1e-3, TOP_M + 1e-3), (0.0, PUMP_MAX_M3S))
    for h, q in states:
        got = integrate(h, q, PLANT, PERIOD_S, leaks)
        steps, dt = chosen.pop()
        assert got == physics._integrate_general(tuple(h), tuple(q), PLANT, steps, dt, leaks)
    assert not chosen
