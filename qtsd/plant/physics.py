"""The modified quadruple-tank plant: eq. (1), its steady state (5) and linear model (9).

Pure functions, SI units throughout (m, m^2, m^3/s, s). The printed
linear model of the paper is wrong; rows 2 and 4 follow ERRATA.md and are
checked against a finite-difference Jacobian of (1) in the tests.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm

# Below this level difference the orifice law sqrt(2 g dh) has an infinite
# slope; the simulator uses a straight line through zero there so that a
# fixed-step integrator stays accurate when two levels meet. 0.1 mm is far
# below the sensors' resolution of interest and changes no steady state.
LAMINAR_BAND_M = 1e-4


@dataclass(frozen=True)
class TankParameters:
    """Geometry and split ratios of the four-tank rig (Table I of the paper)."""

    tank_areas_m2: tuple[float, float, float, float]
    outlet_areas_m2: tuple[float, float, float, float]  # a1, a3 in the walls; a2, a4 to the reservoir
    gamma_a: float  # share of pump A going to T4 (1 - gamma_a to T1)
    gamma_b: float  # share of pump B going to T2 (1 - gamma_b to T3)
    gravity_m_s2: float = 9.8
    tank_height_m: float = 0.20
    # Identification set-ups of Section II.B: the common wall between T1 and T2
    # (first) or T3 and T4 (second) taken out, so that the pair is one tank of
    # area A1 + A2 (A3 + A4) draining through a2 (a4). The controller's model
    # never has a wall removed.
    walls_removed: tuple[bool, bool] = (False, False)

    def with_changes(self, **changes) -> "TankParameters":
        """These parameters with some replaced (by field name)."""
        values = {f: getattr(self, f) for f in self.__dataclass_fields__}
        values.update(changes)
        return TankParameters(**values)


def level_rates(flows_m3s, p: TankParameters, leak_areas_m2=(0.0, 0.0, 0.0, 0.0)):
    """Eq. (1) at fixed pump flows, as a function f(h1, h2, h3, h4) -> dh/dt.

    Reverse flow between the coupled tanks follows ERRATA.md; ``leak_areas_m2``
    are extra holes from each tank to the reservoir. Constants are computed
    once here because the simulator calls f tens of times per cycle; plain
    floats because numpy's per-call overhead dwarfs four values.
    """
    A1, A2, A3, A4 = p.tank_areas_m2
    a1, a2, a3, a4 = p.outlet_areas_m2
    l1, l2, l3, l4 = leak_areas_m2
    q1, q2 = flows_m3s
    g2 = 2.0 * p.gravity_m_s2
    band, slope, sqrt = LAMINAR_BAND_M, math.sqrt(2.0 * p.gravity_m_s2 / LAMINAR_BAND_M), math.sqrt

    def v(dh):  # signed orifice velocity sign(dh) sqrt(2 g |dh|), linear inside the laminar band
        if dh >= band:
            return sqrt(g2 * dh)
        if dh <= -band:
            return -sqrt(-g2 * dh)
        return dh * slope

    in1, in2 = (1.0 - p.gamma_a) * q1, p.gamma_b * q2
    in3, in4 = (1.0 - p.gamma_b) * q2, p.gamma_a * q1
    out2, out4 = a2 + l2, a4 + l4
    merged_12, merged_34 = p.walls_removed

    def f(h1, h2, h3, h4):
        # v() written out for the flows every call has: the integrator calls f 32 times a
        # cycle and a Python call costs as much as the arithmetic. Same expressions as v().
        drain2 = out2 * (sqrt(g2 * h2) if h2 >= band else (h2 * slope if h2 > 0 else 0.0))
        drain4 = out4 * (sqrt(g2 * h4) if h4 >= band else (h4 * slope if h4 > 0 else 0.0))
        leak1 = l1 * v(h1) if l1 and h1 > 0 else 0.0
        leak3 = l3 * v(h3) if l3 and h3 > 0 else 0.0
        if merged_12:  # one tank: both levels move together (they start equal, see merge_levels)
            r1 = r2 = (in1 + in2 - leak1 - drain2) / (A1 + A2)
        else:
            dh = h1 - h2
            q12 = a1 * (sqrt(g2 * dh) if dh >= band else (-sqrt(-g2 * dh) if dh <= -band else dh * slope))
            r1, r2 = (in1 - q12 - leak1) / A1, (in2 + q12 - drain2) / A2
        if merged_34:
            r3 = r4 = (in3 + in4 - leak3 - drain4) / (A3 + A4)
        else:
            dh = h3 - h4
            q34 = a3 * (sqrt(g2 * dh) if dh >= band else (-sqrt(-g2 * dh) if dh <= -band else dh * slope))
            r3, r4 = (in3 - q34 - leak3) / A3, (in4 + q34 - drain4) / A4
        return (r1, r2, r3, r4)

    return f


def plain_rates(h1: float, h2: float, h3: float, h4: float, q1: float, q2: float, p: TankParameters):
    """Eq. (1)'s dh/dt at one point of the usual plant (walls in, no extra hole): level_rates' f with no
    leak, term by term in the same order, so the same floats, without building f and its constants,
    which cost more than one evaluation (the safety layer's prediction and the integrator's first
    look each make one a cycle). The walls must be in: level_rates otherwise."""
    A1, A2, A3, A4 = p.tank_areas_m2
    a1, a2, a3, a4 = p.outlet_areas_m2
    g2, band, sqrt = 2.0 * p.gravity_m_s2, LAMINAR_BAND_M, math.sqrt
    slope = sqrt(2.0 * p.gravity_m_s2 / LAMINAR_BAND_M)
    in1, in2 = (1.0 - p.gamma_a) * q1, p.gamma_b * q2
    in3, in4 = (1.0 - p.gamma_b) * q2, p.gamma_a * q1
    out2, out4 = a2 + 0.0, a4 + 0.0  # f's a2 + l2, a4 + l4
    drain2 = out2 * (sqrt(g2 * h2) if h2 >= band else (h2 * slope if h2 > 0 else 0.0))
    drain4 = out4 * (sqrt(g2 * h4) if h4 >= band else (h4 * slope if h4 > 0 else 0.0))
    dh = h1 - h2
    q12 = a1 * (sqrt(g2 * dh) if dh >= band else (-sqrt(-g2 * dh) if dh <= -band else dh * slope))
    dh = h3 - h4
    q34 = a3 * (sqrt(g2 * dh) if dh >= band else (-sqrt(-g2 * dh) if dh <= -band else dh * slope))
    # f's leak1 and leak3 are 0.0 here: x - 0.0 is x
    return ((in1 - q12 - 0.0) / A1, (in2 + q12 - drain2) / A2, (in3 - q34 - 0.0) / A3, (in4 + q34 - drain4) / A4)


def merge_levels(levels_m, p: TankParameters) -> tuple[float, float, float, float]:
    """The levels once the water of a pair with its wall removed has evened out (volume kept)."""
    A1, A2, A3, A4 = p.tank_areas_m2
    h1, h2, h3, h4 = (float(h) for h in levels_m)
    if p.walls_removed[0]:
        h1 = h2 = (A1 * h1 + A2 * h2) / (A1 + A2)
    if p.walls_removed[1]:
        h3 = h4 = (A3 * h3 + A4 * h4) / (A3 + A4)
    return (h1, h2, h3, h4)


def level_derivatives(levels_m, flows_m3s, p: TankParameters, leak_areas_m2=(0.0, 0.0, 0.0, 0.0)):
    """Eq. (1): dh/dt at the given levels and flows, as a tuple of floats."""
    return level_rates(flows_m3s, p, leak_areas_m2)(*(float(h) for h in levels_m))


def steady_state_levels(flows_m3s, p: TankParameters) -> np.ndarray:
    """Eq. (5): the levels (h1..h4) that constant pump flows settle to."""
    q1, q2 = flows_m3s
    a1, a2, a3, a4 = p.outlet_areas_m2
    two_g = 2.0 * p.gravity_m_s2
    into_t2 = (1.0 - p.gamma_a) * q1 + p.gamma_b * q2
    into_t4 = p.gamma_a * q1 + (1.0 - p.gamma_b) * q2
    h2 = (into_t2 / a2) ** 2 / two_g
    h4 = (into_t4 / a4) ** 2 / two_g
    h1 = h2 + ((1.0 - p.gamma_a) * q1 / a1) ** 2 / two_g
    h3 = h4 + ((1.0 - p.gamma_b) * q2 / a3) ** 2 / two_g
    return np.array([h1, h2, h3, h4])


def split_matrix(p: TankParameters) -> np.ndarray:
    """Rows: total inflow to T2 and to T4 per unit of (q1, q2)."""
    return np.array([[1.0 - p.gamma_a, p.gamma_b], [p.gamma_a, 1.0 - p.gamma_b]])


def flows_for_setpoint(h2_m: float, h4_m: float, p: TankParameters):
    """Inverse of (5): the pump flows that hold (h2, h4), and the levels they give.

    Returns (flows_m3s, levels_m). Raises ValueError when the split makes the
    map singular (gamma_a + gamma_b = 1: the two outputs cannot be set apart).
    A negative flow in the result means the setpoint is not a steady state of
    this plant.
    """
    if h2_m < 0 or h4_m < 0:
        raise ValueError("levels must be >= 0")
    g = p.gravity_m_s2
    a1, a2, a3, a4 = p.outlet_areas_m2
    outflow = np.array([a2 * math.sqrt(2 * g * h2_m), a4 * math.sqrt(2 * g * h4_m)])
    split = split_matrix(p)
    if abs(np.linalg.det(split)) < 1e-9:
        raise ValueError("gamma_a + gamma_b = 1: h2 and h4 cannot be set independently")
    q = np.linalg.solve(split, outflow)
    levels = np.array([
        h2_m + (max((1.0 - p.gamma_a) * q[0], 0.0) / a1) ** 2 / (2 * g),
        h2_m,
        h4_m + (max((1.0 - p.gamma_b) * q[1], 0.0) / a3) ** 2 / (2 * g),
        h4_m,
    ])
    return q, levels


def setpoint_feasible(h2_m: float, h4_m: float, tanks: TankParameters, config) -> str | None:
    """None when (h2, h4) is a steady state within the flow and level limits, else the reason.

    ``config`` is the configuration (qtsd.config.Config); only its ``limits`` are read. Plant logic that
    the configuration, the control protocol, `qtsd check` and the campaigns all apply, so it lives here.
    """
    lim = config.limits
    if not (lim.level_min_m <= h2_m <= lim.level_max_m and lim.level_min_m <= h4_m <= lim.level_max_m):
        return f"outside the level limits [{lim.level_min_m}, {lim.level_max_m}] m"
    try:
        q, h = flows_for_setpoint(h2_m, h4_m, tanks)
    except ValueError as e:
        return str(e)
    if np.any(q < lim.flow_min_m3s) or np.any(q > lim.flow_max_m3s):
        return f"needs pump flows {np.round(q * 1e6, 3).tolist()} ml/s, outside the flow limits"
    if np.any(h < lim.level_min_m) or np.any(h > lim.level_max_m):
        return f"needs levels {np.round(h, 4).tolist()} m, outside the level limits"
    return None


def linearise(levels_m, p: TankParameters):
    """Continuous model (9), corrected per ERRATA.md, at a steady state h0.

    Returns (A, B) for x = h - h0, u = q - q0. Needs h1 > h2 > 0 and
    h3 > h4 > 0, which every steady state with positive flows satisfies.
    """
    h1, h2, h3, h4 = levels_m
    A1, A2, A3, A4 = p.tank_areas_m2
    a1, a2, a3, a4 = p.outlet_areas_m2
    g = p.gravity_m_s2
    if not (h1 > h2 > 0 and h3 > h4 > 0):
        raise ValueError("the operating point needs h1 > h2 > 0 and h3 > h4 > 0")
    tau1 = A1 / a1 * math.sqrt(2 * (h1 - h2) / g)
    tau2 = A2 / a2 * math.sqrt(2 * h2 / g)
    tau3 = A3 / a3 * math.sqrt(2 * (h3 - h4) / g)
    tau4 = A4 / a4 * math.sqrt(2 * h4 / g)
    A = np.array([
        [-1 / tau1, 1 / tau1, 0, 0],
        [A1 / (A2 * tau1), -1 / tau2 - A1 / (A2 * tau1), 0, 0],
        [0, 0, -1 / tau3, 1 / tau3],
        [0, 0, A3 / (A4 * tau3), -1 / tau4 - A3 / (A4 * tau3)],
    ])
    B = np.array([
        [(1 - p.gamma_a) / A1, 0],
        [0, p.gamma_b / A2],
        [0, (1 - p.gamma_b) / A3],
        [p.gamma_a / A4, 0],
    ])
    return A, B


def discretise(A: np.ndarray, B: np.ndarray, period_s: float):
    """Exact zero-order-hold discretisation through one matrix exponential."""
    n, m = B.shape
    block = np.zeros((n + m, n + m))
    block[:n, :n] = A * period_s
    block[:n, n:] = B * period_s
    phi = expm(block)
    return phi[:n, :n], phi[:n, n:]


# Where no level is near a kink of eq. (1) (two coupled levels meeting, T2 or T4 running empty), the
# floor or the top, the rates are smooth and slow (time constants of tens of seconds): RK4 steps of 2 s
# are then as exact as the sensors can tell (0.1 um a period, tests/plant/test_integration_error.py).
SMOOTH_STEP_S = 2.0
# "Near": within twice what the rates at the start would move a level over the interval.
_REACH = 2.0


def integrate(levels_m, flows_m3s, p: TankParameters, duration_s: float, leak_areas_m2=(0.0,) * 4,
              max_step_s: float = 0.5):
    """Advance eq. (1) by ``duration_s`` with classical RK4 (fixed steps <= max_step_s near a kink).

    0.5 s keeps RK4 stable inside the laminar band (there the coupled tanks
    have a rate of about 2.3 /s; RK4 is stable to dt ~ 1.2 s). An interval on
    which no level can reach a kink, the floor or the top takes SMOOTH_STEP_S steps.
    Levels are held between the tank floor and the top: water above the top
    overflows and is lost; a tank cannot hold less than nothing. Returns the new levels.
    Its error against a tight reference integrator is bounded in
    tests/plant/test_integration_error.py (docs/performance.md gives the bounds).
    """
    h1, h2, h3, h4 = levels = (float(levels_m[0]), float(levels_m[1]), float(levels_m[2]), float(levels_m[3]))
    flows = (float(flows_m3s[0]), float(flows_m3s[1]))  # numpy's scalars would make every operation a numpy call
    plain = not (leak_areas_m2[0] or leak_areas_m2[1] or leak_areas_m2[2] or leak_areas_m2[3]
                 or p.walls_removed[0] or p.walls_removed[1])
    r1, r2, r3, r4 = (plain_rates(h1, h2, h3, h4, flows[0], flows[1], p) if plain
                      else level_rates(flows, p, leak_areas_m2)(h1, h2, h3, h4))
    reach, top, band = _REACH * duration_s, p.tank_height_m, LAMINAR_BAND_M
    # Each level's reach over the interval, r * duration twice over, against the kinks, the floor and the top.
    m1, m2, m3, m4 = reach * (r1 if r1 > 0 else -r1), reach * (r2 if r2 > 0 else -r2), \
        reach * (r3 if r3 > 0 else -r3), reach * (r4 if r4 > 0 else -r4)
    smooth = (abs(h1 - h2) > band + m1 + m2 and abs(h3 - h4) > band + m3 + m4
              and h1 - m1 > band and h2 - m2 > band and h3 - m3 > band and h4 - m4 > band
              and h1 + m1 < top and h2 + m2 < top and h3 + m3 < top and h4 + m4 < top)
    step_s = max(max_step_s, SMOOTH_STEP_S) if smooth else max_step_s
    steps = max(1, math.ceil(duration_s / step_s - 1e-9))
    dt = duration_s / steps
    if leak_areas_m2[0] or leak_areas_m2[2] or p.walls_removed[0] or p.walls_removed[1]:
        return _integrate_general(levels, flows, p, steps, dt, leak_areas_m2)
    # The rates at the start are the first step's first stage, to the bit (the same expressions): given, not
    # computed again (4 of a period's 36 square roots).
    return _integrate_plain(levels, flows, p, steps, dt, leak_areas_m2[1], leak_areas_m2[3], (r1, r2, r3, r4))


def _plain_terms(flows_m3s, p: TankParameters, leak2_m2: float, leak4_m2: float) -> tuple[float, ...]:
    """_integrate_plain's constants: the tank areas, the wall and outlet areas, and each tank's inflow."""
    A1, A2, A3, A4 = p.tank_areas_m2
    a1, a2, a3, a4 = p.outlet_areas_m2
    q1, q2 = float(flows_m3s[0]), float(flows_m3s[1])
    return (A1, A2, A3, A4, a1, a3, a2 + leak2_m2, a4 + leak4_m2,
            (1.0 - p.gamma_a) * q1, p.gamma_b * q2, (1.0 - p.gamma_b) * q2, p.gamma_a * q1)


def _integrate_plain(levels_m, flows_m3s, p: TankParameters, steps: int, dt: float, leak2_m2: float,
                     leak4_m2: float, rates_m_s: tuple[float, float, float, float] | None = None):
    """RK4 of the usual plant (walls in, no hole in T1 or T3) with f written out in each stage (a Python call
    per stage otherwise, 32 a 4 s period, as much as the arithmetic). The expressions are level_rates' f term
    by term, in the same order, so the levels are the same floats as _integrate_general's
    (tests/plant/test_integration_error.py holds that). ``rates_m_s``: f at ``levels_m`` (None: computed)."""
    A1, A2, A3, A4, a1, a3, out2, out4, in1, in2, in3, in4 = _plain_terms(flows_m3s, p, leak2_m2, leak4_m2)
    g2, sqrt = 2.0 * p.gravity_m_s2, math.sqrt
    band, slope = LAMINAR_BAND_M, math.sqrt(2.0 * p.gravity_m_s2 / LAMINAR_BAND_M)
    half, sixth, top = 0.5 * dt, dt / 6.0, p.tank_height_m
    h1, h2, h3, h4 = levels_m  # floats: integrate converted them
    for _ in range(steps):
        if rates_m_s is not None:  # the first step, its stage 1 given
            (a1_, a2_, a3_, a4_), rates_m_s = rates_m_s, None
        else:  # stage 1: the rates at (h)
            d = h1 - h2
            q12 = a1 * (sqrt(g2 * d) if d >= band else (-sqrt(-g2 * d) if d <= -band else d * slope))
            d = h3 - h4
            q34 = a3 * (sqrt(g2 * d) if d >= band else (-sqrt(-g2 * d) if d <= -band else d * slope))
            o2 = out2 * (sqrt(g2 * h2) if h2 >= band else (h2 * slope if h2 > 0 else 0.0))
            o4 = out4 * (sqrt(g2 * h4) if h4 >= band else (h4 * slope if h4 > 0 else 0.0))
            a1_, a2_, a3_, a4_ = (in1 - q12) / A1, (in2 + q12 - o2) / A2, (in3 - q34) / A3, (in4 + q34 - o4) / A4
        x1, x2, x3, x4 = h1 + half * a1_, h2 + half * a2_, h3 + half * a3_, h4 + half * a4_
        # stage 2: the rates at (x)
        d = x1 - x2
        q12 = a1 * (sqrt(g2 * d) if d >= band else (-sqrt(-g2 * d) if d <= -band else d * slope))
        d = x3 - x4
        q34 = a3 * (sqrt(g2 * d) if d >= band else (-sqrt(-g2 * d) if d <= -band else d * slope))
        o2 = out2 * (sqrt(g2 * x2) if x2 >= band else (x2 * slope if x2 > 0 else 0.0))
        o4 = out4 * (sqrt(g2 * x4) if x4 >= band else (x4 * slope if x4 > 0 else 0.0))
        b1, b2, b3, b4 = (in1 - q12) / A1, (in2 + q12 - o2) / A2, (in3 - q34) / A3, (in4 + q34 - o4) / A4
        x1, x2, x3, x4 = h1 + half * b1, h2 + half * b2, h3 + half * b3, h4 + half * b4
        # stage 3: the rates at (x)
        d = x1 - x2
        q12 = a1 * (sqrt(g2 * d) if d >= band else (-sqrt(-g2 * d) if d <= -band else d * slope))
        d = x3 - x4
        q34 = a3 * (sqrt(g2 * d) if d >= band else (-sqrt(-g2 * d) if d <= -band else d * slope))
        o2 = out2 * (sqrt(g2 * x2) if x2 >= band else (x2 * slope if x2 > 0 else 0.0))
        o4 = out4 * (sqrt(g2 * x4) if x4 >= band else (x4 * slope if x4 > 0 else 0.0))
        c1, c2, c3, c4 = (in1 - q12) / A1, (in2 + q12 - o2) / A2, (in3 - q34) / A3, (in4 + q34 - o4) / A4
        x1, x2, x3, x4 = h1 + dt * c1, h2 + dt * c2, h3 + dt * c3, h4 + dt * c4
        # stage 4: the rates at (x)
        d = x1 - x2
        q12 = a1 * (sqrt(g2 * d) if d >= band else (-sqrt(-g2 * d) if d <= -band else d * slope))
        d = x3 - x4
        q34 = a3 * (sqrt(g2 * d) if d >= band else (-sqrt(-g2 * d) if d <= -band else d * slope))
        o2 = out2 * (sqrt(g2 * x2) if x2 >= band else (x2 * slope if x2 > 0 else 0.0))
        o4 = out4 * (sqrt(g2 * x4) if x4 >= band else (x4 * slope if x4 > 0 else 0.0))
        d1, d2, d3, d4 = (in1 - q12) / A1, (in2 + q12 - o2) / A2, (in3 - q34) / A3, (in4 + q34 - o4) / A4
        # 2.0, not 2: the same product (2 is exact as a float), without int-by-float's slower path
        h1 = h1 + sixth * (a1_ + 2.0 * b1 + 2.0 * c1 + d1)
        h2 = h2 + sixth * (a2_ + 2.0 * b2 + 2.0 * c2 + d2)
        h3 = h3 + sixth * (a3_ + 2.0 * b3 + 2.0 * c3 + d3)
        h4 = h4 + sixth * (a4_ + 2.0 * b4 + 2.0 * c4 + d4)
        h1 = 0.0 if h1 < 0.0 else (top if h1 > top else h1)
        h2 = 0.0 if h2 < 0.0 else (top if h2 > top else h2)
        h3 = 0.0 if h3 < 0.0 else (top if h3 > top else h3)
        h4 = 0.0 if h4 < 0.0 else (top if h4 > top else h4)
    return (h1, h2, h3, h4)


def _integrate_general(levels_m, flows_m3s, p: TankParameters, steps: int, dt: float, leak_areas_m2):
    """RK4 on level_rates' f: every plant (holes in any tank, walls removed)."""
    half, sixth, top = 0.5 * dt, dt / 6.0, p.tank_height_m
    f = level_rates(flows_m3s, p, leak_areas_m2)
    h1, h2, h3, h4 = levels_m
    for _ in range(steps):
        # The stages as unpacked floats (indexing tuples costs more than the arithmetic).
        a1, a2, a3, a4 = f(h1, h2, h3, h4)
        b1, b2, b3, b4 = f(h1 + half * a1, h2 + half * a2, h3 + half * a3, h4 + half * a4)
        c1, c2, c3, c4 = f(h1 + half * b1, h2 + half * b2, h3 + half * b3, h4 + half * b4)
        d1, d2, d3, d4 = f(h1 + dt * c1, h2 + dt * c2, h3 + dt * c3, h4 + dt * c4)
        h1 = h1 + sixth * (a1 + 2 * b1 + 2 * c1 + d1)
        h2 = h2 + sixth * (a2 + 2 * b2 + 2 * c2 + d2)
        h3 = h3 + sixth * (a3 + 2 * b3 + 2 * c3 + d3)
        h4 = h4 + sixth * (a4 + 2 * b4 + 2 * c4 + d4)
        # Between the floor and the top; the comparisons are cheaper than min(max()).
        h1 = 0.0 if h1 < 0.0 else (top if h1 > top else h1)
        h2 = 0.0 if h2 < 0.0 else (top if h2 > top else h2)
        h3 = 0.0 if h3 < 0.0 else (top if h3 > top else h3)
        h4 = 0.0 if h4 < 0.0 else (top if h4 > top else h4)
    return (h1, h2, h3, h4)
