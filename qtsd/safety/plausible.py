"""Physics plausibility of one channel: a jump eq. (1) cannot explain, and the checks a returning channel passes.

Pure: no I/O, no clock. Both judge a reading against eq. (1) run one period (ERRATA.md's eq. (1))
within ``level_jump_margin_m``:

- JumpCheck: a reading far from the prediction (eq. (1) plus a slowly learnt per-tank trend) is held
  back; a step that stays is accepted the cycle after (a re-zeroed transmitter), with an alarm in the
  log; a reading that keeps drifting is real water (a pump that does not deliver, a leak) and raises
  ``flow_mismatch:Tn``.
- ReturnCheck: a channel that was lost (NE43 failed or out of range, stuck) is trusted again only after
  RETURN_CHECK_CYCLES plausible readings in a row; any failed check restarts the count.
"""

from __future__ import annotations

import math
from typing import Callable

from qtsd.plant.physics import TankParameters, level_derivatives
from qtsd.safety.keys import CHANNELS, FLOW_MISMATCH, PUMPS, TANKS
JUMP_HOLD_CYCLES = 1  # a one-cycle spike is rejected; a step that stays is accepted the cycle after
TREND_GAIN = 0.2  # how fast the physics check learns a tank's steady deviation from eq. (1), per cycle
# A channel that comes back (its loop current in range again, a stuck reading that moves) is not fed
# to the estimator until it has passed the plausibility checks this many cycles in a row after its
# first reading back (which anchors them: the last trusted level is too old to predict from). Each
# check: NE43 in range, eq. (1) run one period from the reading before agrees within
# level_jump_margin_m, and for a transmitter that was stuck, the reading changed. Three (12 s at the
# 4 s period): one agreeing period can be chance (a loose contact that makes for a moment, a
# transmitter still settling after power-up); three in a row follow the tank over a level change of
# a few mm while its pumps are cut. Any failed check restarts the count, so a contact that drops out
# more often than that never releases the interlock, and the tank stays under its blind bound. Not
# more: the tank is blind while it is confirmed, and each cycle is paid from its blind-time budget
# (T2 at the Table II point: about 150 s at full flow with qtsd.safety.blind's bounds).
RETURN_CHECK_CYCLES = 3

SetAlarm = Callable[[str, bool, object], None]
Event = tuple[str, str]


class JumpCheck:
    """One tank's reading against eq. (1): held back as a jump, accepted as a step, or a flow mismatch."""

    def __init__(self, tank: int, margin_m: float, set_alarm: SetAlarm, events: list):
        self.tank = tank
        self.margin_m = margin_m
        self.trend_m = 0.0  # learnt per-cycle deviation of the tank from eq. (1)
        self.mismatch = False  # the tank keeps drifting from the physics: a flow fault
        self.jump_ref_m: float | None = None  # the reading a held jump jumped to
        self._held = 0  # cycles a jump has been held back
        self._set, self._events = set_alarm, events

    def held(self, level: float, physics: float, best_m: float, learn: bool = True) -> bool:
        """True when the reading is held back this cycle as a jump the physics cannot explain.

        ``physics``: eq. (1) one period from ``best_m``, the tank's last good level. The prediction is
        that plus a slowly learnt per-tank trend (model mismatch, a small leak), so only sudden changes
        stand out. A sensor step moves the reading once and then follows the physics from its new
        value: held for a few cycles, then accepted. A pump that stops delivering or a new leak keeps
        the reading drifting every cycle: that is real water, so it is fed to the estimator and alarmed
        (and the trend is not learnt while it lasts, so the alarm clears when the flow comes back). Nor
        is it learnt from a reading that did not change (``learn``): that may be a frozen transmitter.
        """
        # |x| <= margin written as -margin <= x <= margin (the same for every float, NaN included): this
        # runs for every channel every cycle
        margin = self.margin_m
        predicted = physics + self.trend_m
        off = level - predicted
        if self.mismatch:
            if -margin <= off <= margin:
                self.mismatch = False
                self._set(FLOW_MISMATCH[self.tank], False, "")
            return False
        ref = self.jump_ref_m
        if ref is None:
            if -margin <= off <= margin:
                if learn:
                    self.trend_m += TREND_GAIN * off
                return False
            self.jump_ref_m, self._held = level, 1
            return True
        step = physics - best_m  # what the physics moved the tank by this period
        off_ref = level - (ref + step + self.trend_m)
        if -margin <= off <= margin:  # a one-cycle glitch
            self.jump_ref_m = None
            return False
        if abs(off_ref) > margin and (off_ref > 0) == (off > 0):  # drifting on: a flow, not a sensor
            self.jump_ref_m = None
            self.mismatch = True
            self._set(FLOW_MISMATCH[self.tank], True, mismatch_cause(self.tank, off_ref))
            return False
        self.jump_ref_m, self._held = level, self._held + 1
        if self._held <= JUMP_HOLD_CYCLES:
            return True
        self.jump_ref_m = None
        self._events.append(("alarm", f"h{self.tank + 1} stepped {off * 1e3:+.1f} mm away from the physics and "
                                      f"stayed: accepted as the new level after {JUMP_HOLD_CYCLES} cycles; "
                                      f"check the transmitter"))
        return False


def mismatch_cause(i: int, off: float) -> str:
    """Why tank i drifts from eq. (1) by ``off`` m a cycle, in the words of flow_mismatch's alarm."""
    t = TANKS[i]
    slower = off < 0
    direct = {0: 0, 2: 1}.get(i)  # T1 and T3 are fed by one pump and nothing else
    if direct is not None and slower:
        return (f"{t} fills {-off * 1e3:.1f} mm per cycle slower than pump {PUMPS[direct]}'s commanded flow "
                f"allows: the pump does not deliver, or {t} leaks")
    return f"{t} moves {off * 1e3:+.1f} mm per cycle away from what it did before: a leak, a valve or a pump"


class ReturnCheck:
    """One channel on its way back after a loss: RETURN_CHECK_CYCLES plausible readings in a row."""

    def __init__(self, channel: int, margin_m: float, max_check_s: float, tanks: TankParameters, events: list):
        self.channel = channel
        self.margin_m, self.max_check_s, self.tanks = margin_m, max_check_s, tanks
        self.lost = False  # lost since it failed or froze: not trusted until the checks pass
        self.ref_m = math.nan  # the reading before, what the next check predicts from
        self._checks = 0  # checks passed in a row
        self._t_s = math.nan  # the time of the reading before
        self._step_m = math.nan  # how far the reading before moved from the one before it
        self._was_stuck = False  # it was stuck: its reading must move
        self._events = events

    def lose(self, stuck: bool = False) -> None:
        """The channel is not a measurement (failed, out of range, stuck): when it reads again it must
        pass RETURN_CHECK_CYCLES checks before it is trusted."""
        self.lost = True
        self._checks = 0
        self.ref_m = self._step_m = math.nan
        self._was_stuck = self._was_stuck or stuck

    def trusted(self, t_s: float, level: float, moved: bool, refs, flows_m3s, trend_m: float) -> bool:
        """One reading of the returning channel: True when it has now passed RETURN_CHECK_CYCLES checks
        in a row, so it is trusted again from this cycle on. ``refs``: the levels to predict from (each
        returning channel's reading before, the others' last good levels); ``trend_m``: the tank's learnt
        deviation from eq. (1)."""
        i = self.channel
        dt = t_s - self._t_s
        ok = (flows_m3s is not None and all(map(math.isfinite, refs)) and 0.0 < dt <= self.max_check_s
              and (moved or not self._was_stuck))
        margin = self.margin_m
        if ok:
            rate = level_derivatives(refs, flows_m3s, self.tanks)[i]
            physics = min(max(refs[i] + rate * dt, 0.0), self.tanks.tank_height_m) + trend_m
            # eq. (1) from the reading before; or, where eq. (1) cannot explain the tank (a valve that
            # moved, a leak: real water, as flow_mismatch has it), on as it moved the cycle before
            ok = abs(level - physics) <= margin or abs(level - refs[i] - self._step_m) <= margin
        self._checks = self._checks + 1 if ok else 0
        ref = self.ref_m
        self._step_m = level - ref if 0.0 < dt <= self.max_check_s else math.nan  # NaN if ref is
        self.ref_m, self._t_s = level, t_s
        if self._checks < RETURN_CHECK_CYCLES:
            return False
        self.lost = self._was_stuck = False
        self._events.append(("sensor_trusted", f"{CHANNELS[i]} reads again and followed eq. (1) for "
                                               f"{RETURN_CHECK_CYCLES} cycles: trusted again at {level:.4f} m; "
                                               f"the estimate of {TANKS[i]} restarts from it"))
        return True
