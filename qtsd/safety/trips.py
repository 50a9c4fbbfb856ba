"""Trips and interlocks per tank, and the level alarms: what stops the pumps that feed a tank.

Pure: no I/O, no clock. IEC 61511's split, as ARCHITECTURE.md has it:
- a high-high trip on a measured level (``high_high:Tn``) stops every pump that feeds the tank,
  directly or through the tank that drains into it, and latches until an operator resets it on a
  measured level below the trip level minus the deadband;
- a blind interlock (``trip_blind:Tn``) stops them while the tank cannot be seen: its estimate reached
  the trip level, or its blind-time budget (qtsd.safety.blind) ran out. It releases by itself once the
  tank is measured again below the trip level minus the deadband; measured at the trip level, it
  becomes a latched high-high trip;
- high and low alarms (``high:Tn``, ``low:Tn``) with hysteresis warn and do not act (NE107's
  "out of specification").
"""

from __future__ import annotations

import math
from typing import Callable

from qtsd.safety.blind import BlindLevels
from qtsd.safety.keys import BLIND, HIGH, HIGH_HIGH, LOW, PUMPS, TANKS, TRIP_BLIND
from qtsd.safety.plausible import SetAlarm

HIGH_KEYS, LOW_KEYS, BLIND_KEYS, TRIP_BLIND_KEYS = HIGH, LOW, BLIND, TRIP_BLIND  # the names layer.py exports
TANK_INDICES = (0, 1, 2, 3)  # a loop over the tanks without range()'s call


def feeding_pumps(gamma_a: float, gamma_b: float) -> tuple[tuple[int, ...], ...]:
    """Per tank, the pumps (0 = A, 1 = B) that put water into it.

    Pump A splits between T1 (1 - gamma_a) and T4 (gamma_a), pump B between
    T3 (1 - gamma_b) and T2 (gamma_b); T1 drains into T2 and T3 into T4, so
    what feeds T1 also feeds T2, and what feeds T3 also feeds T4.
    """
    direct = (
        {0} if gamma_a < 1 else set(),
        {1} if gamma_b > 0 else set(),
        {1} if gamma_b < 1 else set(),
        {0} if gamma_a > 0 else set(),
    )
    fed = (direct[0], direct[1] | direct[0], direct[2], direct[3] | direct[2])
    return tuple(tuple(sorted(s)) for s in fed)


class Trips:
    """The latched trips and blind interlocks, judged each cycle; the level alarms beside them."""

    def __init__(self, rules, feeders, period_s: float, set_alarm: SetAlarm, events: list, active: dict):
        self.rules = rules  # [safety]: trip levels, deadbands, alarm levels
        self.feeders = feeders  # per tank, the pumps that feed it (feeding_pumps)
        self.period_s = period_s
        self.tripped: set[int] = set()  # tank indices whose feeding pumps are stopped
        self.blind: set[int] = set()  # those of them that are blind interlocks (release by themselves)
        self._set, self._events = set_alarm, events
        self._active = active  # the register's active alarms: one off that was off needs no call
        # Per tank, from the configuration alone (frozen): its name, the high alarm and where it clears
        # (its level minus the deadband), the low alarm and where it clears, the trip level and the level
        # a blind interlock releases below. Each the same float the rules give, computed once.
        s = rules
        self._levels = tuple((TANKS[i], s.high_alarm_m[i], s.high_alarm_m[i] - s.alarm_deadband_m, s.low_alarm_m[i],
                              s.low_alarm_m[i] + s.alarm_deadband_m, s.trip_level_m[i],
                              s.trip_level_m[i] - s.trip_deadband_m) for i in range(4))
        # Per tank, (low alarm, high alarm): strictly between, with no alarm on and no blind interlock, a level
        # raises nothing and trips nothing (the configuration holds high_alarm_m <= trip_level_m).
        self._quiet_m = tuple((lo, hi) for _, hi, _, lo, _, _, _ in self._levels)

    def _pumps(self, i: int) -> str:
        return ", ".join(PUMPS[j] for j in self.feeders[i])

    def _release_level_m(self, i: int) -> float:
        return self.rules.trip_level_m[i] - self.rules.trip_deadband_m

    def judge(self, levels_m, is_measured: Callable[[int], bool], alarms: dict) -> None:
        """The level alarms and trips on this cycle's levels (NaN: unknown, judged on nothing).
        ``is_measured(i)``: tank i's level is a trusted measurement, not an estimate (asked only of a tank
        at its trip level or under a blind interlock: it decides nothing else); ``alarms``: the active
        alarms (the hysteresis needs to know which are on)."""
        tripped, blind, inf = self.tripped, self.blind, math.inf
        if not alarms and not blind:  # no alarm on: a level between its low and high alarm has nothing to judge
            (lo1, hi1), (lo2, hi2), (lo3, hi3), (lo4, hi4) = self._quiet_m
            h1, h2, h3, h4 = levels_m
            if lo1 < h1 < hi1 and lo2 < h2 < hi2 and lo3 < h3 < hi3 and lo4 < h4 < hi4:  # (most cycles)
                return
        for i, h in enumerate(levels_m):
            if not -inf < h < inf:  # isfinite, without a call
                continue
            t, hi, hi_off, lo, lo_off, trip, release = self._levels[i]
            hi_key, lo_key = HIGH_KEYS[i], LOW_KEYS[i]
            hi_on, lo_on = hi_key in alarms, lo_key in alarms
            high = h >= hi or (hi_on and h > hi_off)
            if high or hi_on:  # off and was off: nothing to tell the register
                self._set(hi_key, high, lambda: f"{t} at {h:.4f} m, high alarm {hi} m")
            low = h <= lo or (lo_on and h < lo_off)
            if low or lo_on:
                self._set(lo_key, low, lambda: f"{t} at {h:.4f} m, low alarm {lo} m")
            if h < trip and i not in blind:
                continue  # below its trip level and no blind interlock to release: nothing to judge
            measured = is_measured(i)
            if h >= trip and (i not in tripped or (measured and i in blind)):
                self._trip(i, h, measured)
            elif i in blind and measured and h < release:
                self._release(i, h)

    def _trip(self, i: int, h: float, measured: bool) -> None:
        """On a measured level: latched until reset. On the estimate of a tank that is not measured: an
        interlock, as the blind budget's (released on a measured level)."""
        t, level = TANKS[i], self.rules.trip_level_m[i]
        self.tripped.add(i)
        if measured:
            self.blind.discard(i)
            self._events.append(("trip", f"{t} at {h:.4f} m >= trip level {level} m: "
                                         f"pump(s) {self._pumps(i)} stopped until an operator resets the trip"))
        else:
            self.blind.add(i)
            self._events.append(("trip", f"trip_blind:{t}: {t} not measured, its estimate {h:.4f} m >= "
                                         f"trip level {level} m: pump(s) {self._pumps(i)} stopped "
                                         f"until it is measured below {self._release_level_m(i):.4f} m"))

    def _release(self, i: int, level_m: float) -> None:
        """A blind interlock gives its pumps back: the tank is measured again (its channel passed the
        return checks) below the trip level minus the deadband."""
        self.tripped.discard(i)
        self.blind.discard(i)
        t = TANKS[i]
        self._events.append(("trip_released", f"trip_blind:{t} released: {t} is measured again at "
                                              f"{level_m:.4f} m, below {self._release_level_m(i):.4f} m "
                                              f"(trip level minus deadband): pump(s) {self._pumps(i)} given back"))

    def stop_fed(self, flows: list[float]) -> None:
        """Every pump that feeds a tripped tank gets 0 (``flows`` changed in place)."""
        for i in self.tripped:
            for j in self.feeders[i]:
                flows[j] = 0.0

    def spend_blind_budget(self, flows: list[float], blind: BlindLevels) -> None:
        """Stop the pumps feeding a blind tank once its budget is less than a period: at the flows they
        would get, its bound would pass the trip level before the next cycle can act. ``flows`` is
        changed in place; ``blind:Tn`` says each blind tank's bound and budget."""
        bounds, s = blind.bound_m, self.rules
        budget: list[float | None] = [None] * 4
        tripped = bounds != [None] * 4  # every tank measured (most cycles): no budget to spend
        while tripped:  # a trip stops pumps, which only slows the other tanks: repeat until none trips
            tripped = False
            for i in range(4):
                bound = bounds[i]
                if bound is None or i in self.tripped:
                    continue
                rate = blind.rise_rate_m_s(i, flows)
                room = s.trip_level_m[i] - bound
                budget[i] = max(room, 0.0) / rate if rate > 0 else math.inf
                if room > rate * self.period_s or not any(flows[j] > 0 for j in self.feeders[i]):
                    continue  # budget left, or no pump to stop (a tank above may still drain into it)
                self.tripped.add(i)
                self.blind.add(i)
                tripped = True
                for j in self.feeders[i]:
                    flows[j] = 0.0
                t = TANKS[i]
                self._events.append(("trip", f"trip_blind:{t}: {t} not measured since t={blind.since_s[i]:g} s; "
                                             f"with every inflow and no outflow it may be at {bound:.4f} m, "
                                             f"trip level {s.trip_level_m[i]} m: pump(s) {self._pumps(i)} stopped "
                                             f"until it is measured again below {self._release_level_m(i):.4f} m"))
        active = self._active
        for i in TANK_INDICES:
            b, left = bounds[i], budget[i]
            if b is None and BLIND_KEYS[i] not in active:
                continue
            self._set(BLIND_KEYS[i], b is not None,
                      lambda: f"{TANKS[i]} not measured: at most {b:.4f} m; "
                              + ("its pumps are stopped by a trip" if left is None else
                                 "no inflow now" if left == math.inf else
                                 f"its pumps may run {left:.0f} s more at these flows"))

    def blind_alarms(self) -> None:
        """``trip_blind:Tn`` stands while tank n's blind interlock does."""
        blind, active = self.blind, self._active
        for i in TANK_INDICES:
            if i not in blind and TRIP_BLIND_KEYS[i] not in active:
                continue
            self._set(TRIP_BLIND_KEYS[i], i in blind,
                      lambda: f"{TANKS[i]} was tripped while its level was not measured: its pumps are stopped "
                              f"until it is measured again below {self._release_level_m(i):.4f} m")

    def names(self) -> list[str]:
        """The latched trips, as the log and the status reply name them."""
        if not self.tripped:  # most cycles
            return []
        return [TRIP_BLIND[i] if i in self.blind else HIGH_HIGH[i] for i in sorted(self.tripped)]

    def reset(self, tank: str | None, levels_m) -> str:
        """An operator resets the latched trip of ``tank`` ("T1".."T4", None = all) on ``levels_m`` (NaN or
        None: not measured). Returns what was done or raises ValueError with the reason it was refused."""
        wanted = sorted(self.tripped) if tank is None else [TANKS.index(tank)] if tank in TANKS else None
        if wanted is None:
            raise ValueError(f"unknown tank {tank!r}: expected one of {', '.join(TANKS)}")
        if not wanted or (tank is not None and TANKS.index(tank) not in self.tripped):
            raise ValueError(f"no latched trip on {tank or 'any tank'}")
        for i in wanted:
            below = self._release_level_m(i)
            h = levels_m[i] if levels_m is not None else math.nan
            if not math.isfinite(h):
                raise ValueError(f"{TANKS[i]} is not measured: a trip resets only on a measured level "
                                 f"below {below:.4f} m")
            if h >= below:
                raise ValueError(f"{TANKS[i]} is at {h:.4f} m: a trip resets only below {below:.4f} m")
        for i in wanted:
            self.tripped.discard(i)
            self.blind.discard(i)
        done = ", ".join(TANKS[i] for i in wanted)
        self._events.append(("trip_reset", f"trip on {done} reset by the operator"))
        return f"trip on {done} reset"
