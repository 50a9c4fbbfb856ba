"""How high can a tank be that is not measured? The safety layer's blind-time budget.

When a level channel is lost (an open loop, a current out of range, a stuck
transmitter), the estimator runs that tank on the model, and the model cannot
see a closed outlet or a leak. So the safety layer never judges a blind tank
on the estimate alone. It keeps a bound that only eq. (1)'s mass balance and
the pump flows can give, with no outflow at all:

- T1 (T3) gains at most its share of its pump, (1 - gamma_a) q_A
  ((1 - gamma_b) q_B). Water from T2 (T4) can flow back into it only while T2
  (T4) is the higher of the two, so its level stays below
  max(last trusted level, highest level of T2 seen since) + inflow / A1.
- T2 (T4) with T1 (T3) measured: whatever T2 gained came from its own share of
  the pumps or from T1, and T1 passed on at most what it received minus what it
  kept: V2(t) - V2(s) <= Q2 + Q1 - A1 (h1(t) - h1(s)), Q the inflow volumes
  since s. And water runs from T1 into T2 only while h1 > h2, so T1 can raise
  T2 no higher than T1 itself: at the last moment it did, h2 <= h1, and since
  then T2 gained at most its own share. So h2(t) <= max(h2(s), highest h1
  since s) + Q2 / A2 too, and the bound is the lower of the two. At a steady
  state T1 passes on some 6 ml/s, about all that T2 drains, so the first
  clause alone gives T2 half a minute; the second, minutes. A leak anywhere
  only makes the true level lower.
- Both tanks of a pair blind: the higher of the two rises at most as fast as
  the faster of the two direct inflows (water between them runs downhill), so
  both stay below max(bounds when they were lost) + integral of
  max(in1 / A1, in2 / A2).

The flows are the ones that reached the pumps. When a write failed, a pump may
hold either its last acknowledged output or the one that failed (a DAQ holds
its outputs when unplugged), so the larger of the two is used.

The bound starts from the last level the safety layer trusted: the last
reading fed to the estimator, or, for a stuck transmitter, the reading at
which it froze (its later readings are retracted). A tank lost with no
trusted level at all is taken as full.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

PAIRS = ((0, 1), (2, 3))  # (upper, lower): T1 drains into T2, T3 into T4
PARTNER = (1, 0, 3, 2)
UPPER = (True, False, True, False)
TANK_INDICES = (0, 1, 2, 3)  # a loop over the tanks without range()'s call


def tank_inflows_m3s(flows_m3s, gamma_a: float, gamma_b: float) -> tuple[float, float, float, float]:
    """The direct inflow of each tank from the pumps: A to T1 and T4, B to T3 and T2 (eq. (1))."""
    qa, qb = flows_m3s
    return ((1.0 - gamma_a) * qa, gamma_b * qb, (1.0 - gamma_b) * qb, gamma_a * qa)


class Anchor(NamedTuple):
    """Where a tank's bound starts from: its last trusted level, and what the pumps had put in by then.
    A tuple, not a frozen dataclass: four are made every cycle, at a third of the cost."""

    level_m: float  # the trusted level at the anchor's time
    inflow_m3: tuple[float, float, float, float]  # the cumulative direct inflow of every tank then
    # For T1/T3: the highest level of the tank below seen since. For T2/T4: an upper bound on the
    # level of the tank above at the anchor's time.
    partner_m: float
    # For T2/T4: the highest level (an upper bound on it) of the tank above seen since the anchor.
    above_max_m: float = 0.0


# Anchor(level_m, inflow_m3, partner_m, above_max_m) as the NamedTuple's own __new__ makes it (tuple.__new__
# of the class and the four fields, all given), without the Python call around it: four are made every cycle.
new_anchor = tuple.__new__


class BlindLevels:
    """Upper bounds on the true levels of the tanks that are not measured; pure, no clock."""

    def __init__(self, areas_m2, gamma_a: float, gamma_b: float, top_m: float):
        self.areas_m2 = tuple(areas_m2)
        self.gamma_a, self.gamma_b, self.top_m = gamma_a, gamma_b, top_m
        # each tank's share of its pump (eq. (1)), once: the same floats tank_inflows_m3s computes
        self._split = (1.0 - gamma_a, gamma_b, 1.0 - gamma_b, gamma_a)
        self.bound_m: list[float | None] = [None] * 4  # None: measured this cycle
        self.since_s: list[float | None] = [None] * 4  # when each tank's bound started
        self._inflow_m3 = [0.0] * 4  # cumulative direct inflow of each tank
        self._anchor: list[Anchor | None] = [None] * 4
        self._run_anchor: list[Anchor | None] = [None] * 4  # the anchor at the start of a run of equal readings
        self._pair_m: list[float | None] = [None, None]  # bound on both levels of a blind pair
        self._known_m: list[Any] = [None] * 4  # last cycle's measured levels (None: not measured)
        self._by_height = [False] * 4  # lower tanks: the bound is the one from the tank above's height
        self._from_upper_m3s = [0.0] * 4  # lower tanks: what the tank above passed on last period (measured)
        self._t_s: float | None = None

    def update(self, t_s: float, fed_m, run_start, retract, flows_m3s) -> None:
        """One cycle. ``fed_m``: the levels (floats) fed to the estimator (NaN: not measured); ``run_start[i]``:
        channel i's raw reading changed this cycle; ``retract[i]``: channel i is stuck, so its readings
        since its run started are not trusted; ``flows_m3s``: the pump flows (upper bounds) since the
        last cycle. Written out for the four tanks where it runs every cycle (a call costs as much as the
        arithmetic)."""
        dt = 0.0 if self._t_s is None else t_s - self._t_s
        if dt < 0.0:  # max(dt, 0.0)
            dt = 0.0
        self._t_s = t_s
        s1, s2, s3, s4 = self._split
        q_a, q_b = flows_m3s
        inflow = (s1 * q_a, s2 * q_b, s3 * q_b, s4 * q_a)  # tank_inflows_m3s
        m3 = self._inflow_m3
        m3[0] += inflow[0] * dt
        m3[1] += inflow[1] * dt
        m3[2] += inflow[2] * dt
        m3[3] += inflow[3] * dt
        prev_known: list[Any] = self._known_m
        h1, h2, h3, h4 = fed_m
        inf = math.inf
        if (-inf < h1 < inf and -inf < h2 < inf and -inf < h3 < inf and -inf < h4 < inf
                and not (retract[0] or retract[1] or retract[2] or retract[3])):
            self._all_measured([h1, h2, h3, h4], prev_known, inflow, dt, run_start)  # most cycles: no bound
            return
        # None where not measured. Typed Any: each clause below reads a tank's bound only where it is blind
        # and its level only where it is measured, which the types cannot say.
        known: list[Any] = [h if -inf < h < inf and not retract[i] else None for i, h in enumerate(fed_m)]
        for i in range(4):
            if retract[i] and self._run_anchor[i] is not None:
                self._anchor[i] = self._run_anchor[i]
        bound: list[Any] = [None] * 4
        for i in range(4):  # T1 before T2, T3 before T4: a lower tank's bound uses the upper one's
            if known[i] is None:
                bound[i] = self._bound_from_anchor(i, known, bound)
        for p, (u, low) in enumerate(PAIRS):
            if known[u] is None and known[low] is None:
                pair = self._pair_m[p]
                if pair is None:
                    pair = min(max(bound[u], bound[low]), self._pair_start(u, low))
                else:
                    a_u, a_l = self.areas_m2[u], self.areas_m2[low]
                    pair += max(inflow[u] / a_u, inflow[low] / a_l) * dt
                self._pair_m[p] = pair
                bound[u] = min(bound[u], pair)
                bound[low] = min(bound[low], pair)
            else:
                self._pair_m[p] = None
            # What the tank above passed on last period, by its measured change (for the look-ahead).
            if known[u] is not None and prev_known[u] is not None and dt > 0:
                self._from_upper_m3s[low] = inflow[u] - self.areas_m2[u] * (known[u] - prev_known[u]) / dt
        level_now: list[float] = [k if k is not None else b for k, b in zip(known, bound)]
        self._carry_anchors(t_s, known, level_now, run_start)
        self._known_m, self.bound_m = known, bound

    def _all_measured(self, known: list[float], prev_known: list[Any], inflow, dt: float, run_start) -> None:
        """update() when every tank is measured: the same steps, with the branches for a blind tank left out."""
        areas = self.areas_m2
        self._pair_m[0] = self._pair_m[1] = None
        for u, low in PAIRS:  # what the tank above passed on last period, by its measured change
            if prev_known[u] is not None and dt > 0:
                self._from_upper_m3s[low] = inflow[u] - areas[u] * (known[u] - prev_known[u]) / dt
        if run_start[0] and run_start[1] and run_start[2] and run_start[3]:
            # Every reading changed too (most cycles, on noisy transmitters): _carry_anchors gives each tank
            # a new anchor, its run's too, from its level and its partner's, and clears its since_s; written out.
            m3 = self._inflow_m3
            inflow_m3 = (m3[0], m3[1], m3[2], m3[3])
            h1, h2, h3, h4 = known
            anchors = [new_anchor(Anchor, (h1, inflow_m3, h2, h2)), new_anchor(Anchor, (h2, inflow_m3, h1, h1)),
                       new_anchor(Anchor, (h3, inflow_m3, h4, h4)), new_anchor(Anchor, (h4, inflow_m3, h3, h3))]
            self._anchor[:] = anchors
            self._run_anchor[:] = anchors
            since_s = self.since_s
            since_s[0] = since_s[1] = since_s[2] = since_s[3] = None
        else:
            self._carry_anchors(0.0, known, known, run_start)
        self._known_m, self.bound_m = known, [None] * 4

    def _carry_anchors(self, t_s: float, known: list[Any], level_now: list[float], run_start) -> None:
        """Each anchor carries on the highest level its partner reached; a measured tank gets a new one."""
        m3 = self._inflow_m3
        inflow_m3 = (m3[0], m3[1], m3[2], m3[3])
        anchor, run_anchor, since_s = self._anchor, self._run_anchor, self.since_s
        for i in TANK_INDICES:
            # keep the highest level the partner reached: for an upper tank, the back-flow clause; for a
            # lower one, the height the tank above can raise it to
            seen, level = level_now[PARTNER[i]], known[i]
            if level is not None and run_start[i]:  # a new anchor, which starts its run too: nothing to carry
                anchor[i] = run_anchor[i] = new_anchor(Anchor, (level, inflow_m3, seen, seen))
                since_s[i] = None
                continue
            # a measured tank's anchor is made anew below: only its run's anchor is carried on
            for anchors in (run_anchor,) if level is not None else (anchor, run_anchor):
                a = anchors[i]
                if a is None:
                    continue
                if UPPER[i]:
                    if seen > a.partner_m:
                        anchors[i] = Anchor(a.level_m, a.inflow_m3, seen, a.above_max_m)
                elif seen > a.above_max_m:
                    anchors[i] = Anchor(a.level_m, a.inflow_m3, a.partner_m, seen)
            if level is not None:
                anchor[i] = new_anchor(Anchor, (level, inflow_m3, seen, seen))
                since_s[i] = None
            elif since_s[i] is None:
                since_s[i] = t_s

    def _bound_from_anchor(self, i: int, known, bound) -> float:
        a = self._anchor[i]
        self._by_height[i] = False
        if a is None:
            return self.top_m  # never trusted: it may be full
        area = self.areas_m2[i]
        gained_m3 = self._inflow_m3[i] - a.inflow_m3[i]
        if UPPER[i]:
            return max(a.level_m, a.partner_m) + gained_m3 / area
        u = PARTNER[i]
        upper_now_m = known[u] if known[u] is not None else 0.0  # lower bound on the tank above now
        passed_m3 = self._inflow_m3[u] - a.inflow_m3[u] - self.areas_m2[u] * (upper_now_m - a.partner_m)
        # the tank above raises this one no higher than itself: its highest level since, now included
        above_m = max(a.above_max_m, known[u] if known[u] is not None else bound[u])
        by_volume = a.level_m + (gained_m3 + passed_m3) / area
        by_height = max(a.level_m, above_m) + gained_m3 / area
        self._by_height[i] = by_height < by_volume
        return min(by_volume, by_height)

    def _pair_start(self, u: int, low: int) -> float:
        """A bound on both levels of a pair that has just become blind: the higher of the two at either
        tank's anchor, plus every direct inflow of both since (the integral of the faster one is less)."""
        best = self.top_m
        for a in (self._anchor[u], self._anchor[low]):
            if a is not None:
                gained_m = sum((self._inflow_m3[i] - a.inflow_m3[i]) / self.areas_m2[i] for i in (u, low))
                best = min(best, max(a.level_m, a.partner_m) + gained_m)
        return best

    def rise_rate_m_s(self, i: int, flows_m3s) -> float:
        """How fast blind tank i can rise at most with these pump flows (for the budget)."""
        inflow = tank_inflows_m3s(flows_m3s, self.gamma_a, self.gamma_b)
        p = PARTNER[i]
        if self.bound_m[p] is not None:  # the pair is blind: the faster direct inflow
            return max(inflow[i] / self.areas_m2[i], inflow[p] / self.areas_m2[p])
        if UPPER[i]:
            return inflow[i] / self.areas_m2[i]
        # The clause that gives the bound now: the lower of the two rises no faster than it does. By
        # height, the tank above may set a new highest level at most at its own inflow.
        if self._by_height[i]:
            return inflow[i] / self.areas_m2[i] + inflow[p] / self.areas_m2[p]
        return (inflow[i] + max(inflow[p], self._from_upper_m3s[i], 0.0)) / self.areas_m2[i]
