"""One level channel's screening: is this cycle's reading a measurement the estimator may use?

Pure: no I/O, no clock. In order, each cycle (the alarm each raises):
- NAMUR NE43 on the loop current: failed (below 3.6 mA or above 21 mA: ``sensor_failed:hn``) or outside
  the measuring range (``sensor_out_of_range:hn``; qtsd.plant.signals gives the status);
- stuck (qtsd.safety.stuck: ``sensor_stuck:hn``);
- a channel that was lost by any of those passes the return checks (qtsd.safety.plausible.ReturnCheck)
  before it is fed again;
- otherwise a jump eq. (1) cannot explain is held back (qtsd.safety.plausible.JumpCheck:
  ``sensor_implausible:hn``, or ``flow_mismatch:Tn`` for real water).
"""

from __future__ import annotations

import math

from qtsd.plant.physics import TankParameters
from qtsd.plant.signals import FAILED, OK
from qtsd.safety.keys import CHANNELS, SENSOR_FAILED, SENSOR_IMPLAUSIBLE, SENSOR_OUT_OF_RANGE, SENSOR_STUCK
from qtsd.safety.plausible import JumpCheck, ReturnCheck, SetAlarm
from qtsd.safety.stuck import StuckCheck

NAN = math.nan
# The alarms of every channel's own rules (ChannelScreen.keys): while none is on, a cycle whose four readings
# are all quiet takes screen_quiet.
CHANNEL_KEYS = frozenset((*SENSOR_FAILED, *SENSOR_OUT_OF_RANGE, *SENSOR_STUCK, *SENSOR_IMPLAUSIBLE))


class ChannelScreen:
    """Channel i's rules, composed: NE43 status, stuck detection, the return checks, the jump check."""

    def __init__(self, i: int, stuck_cycles: int, margin_m: float, max_check_s: float, tanks: TankParameters,
                 set_alarm: SetAlarm, events: list, active: dict):
        self.i = i
        self.keys = (SENSOR_FAILED[i], SENSOR_OUT_OF_RANGE[i], SENSOR_STUCK[i], SENSOR_IMPLAUSIBLE[i])
        self.stuck = StuckCheck(i, stuck_cycles, tanks)
        self.jump = JumpCheck(i, margin_m, set_alarm, events)
        self.back = ReturnCheck(i, margin_m, max_check_s, tanks, events)
        self._set = set_alarm
        # The register's active alarms: a condition that is off and was off needs no call (most, most cycles).
        self._active = active

    def screen(self, t_s: float, raw_v: float, same: bool, status: str, level: float, current_a: float,
               ctx: tuple) -> tuple[float, bool]:
        """(the level the estimator may use, NaN if none; True when it is trusted again this cycle).

        ``same``: the raw reading equals the last one. ``ctx``: what every channel shares this cycle,
        (t_s, best_m, flows_m3s or None, dt_s, step_m, predicted or None, refs or None) - the last good
        levels, the applied flows when known, eq. (1)'s prediction of every tank, the levels a returning
        channel is checked against."""
        _, best, flows, dt, step_m, predicted, refs = ctx
        i, name, keys, stuck_check = self.i, CHANNELS[self.i], self.keys, self.stuck
        moved_m = stuck_check.read(raw_v, same, level, status == FAILED, best, flows, dt, step_m)
        active, current_ma = self._active, current_a * 1e3
        failed, out_of_range, stuck = status == FAILED, status != OK and status != FAILED, stuck_check.stuck
        if failed or keys[0] in active:
            self._set(keys[0], failed, lambda: f"{name} loop current {current_ma:.2f} mA: NE43 failed sensor or wire")
        if out_of_range or keys[1] in active:
            self._set(keys[1], out_of_range, lambda: f"{name} loop current {current_ma:.2f} mA: outside 3.8-20.5 mA")
        if stuck or keys[2] in active:
            repeats = stuck_check.repeats + 1
            self._set(keys[2], stuck,
                      lambda: f"{name} has read exactly {raw_v!r} V for {repeats} cycles while eq. (1) says the "
                              f"level moved by {moved_m * 1e3:.3f} mm (the input resolves {step_m[i] * 1e3:.4f} mm)")
        readable = status == OK and -math.inf < level < math.inf  # isfinite, without a call
        usable = readable and not stuck
        if not usable:
            self.back.lose(stuck)
        elif self.back.lost:
            self.jump.jump_ref_m = None
            trusted = self.back.trusted(t_s, level, not same, refs, flows, self.jump.trend_m)
            if readable:
                stuck_check.history.append(level)
            if keys[3] in active:
                self._set(keys[3], False, "")
            return (level if trusted else NAN), trusted
        held = False
        if usable and predicted is not None:
            held = self.jump.held(level, predicted[i], best[i], learn=not same)
        else:
            self.jump.jump_ref_m = None
        if held or keys[3] in active:
            expected = predicted[i] if predicted else NAN
            self._set(keys[3], held, lambda: f"{name} jumped to {level:.4f} m, the physics says {expected:.4f} m")
        if readable:
            stuck_check.history.append(level)
        return (level if usable and not held else NAN), False


def screen_quiet(channels, raw_v, levels_m, predicted_m, best_m) -> tuple[float, float, float, float]:
    """ChannelScreen.screen of the four channels at once in the cycle most cycles are: every reading NE43 OK,
    finite and changed since the last, no channel on its way back, none of the channels' alarms on
    (CHANNEL_KEYS) and eq. (1)'s prediction at hand (the caller checks). Each channel's rules then come down
    to a new run of the stuck check (StuckCheck.changed), the jump check, and the reading kept for the rate
    before a freeze: the same calls in the same order as screen makes them, channel after channel, so the
    same state, alarms and events, without the four calls' checks that find nothing to do."""
    out = list(levels_m)
    for c, raw, level, expected, best in zip(channels, raw_v, levels_m, predicted_m, best_m):
        stuck = c.stuck
        stuck.changed(raw, level)
        if c.jump.held(level, expected, best, True):  # learns: the reading changed
            out[c.i] = NAN
            c._set(c.keys[3], True, f"{CHANNELS[c.i]} jumped to {level:.4f} m, the physics says {expected:.4f} m")
        stuck.history.append(level)
    return (out[0], out[1], out[2], out[3])
