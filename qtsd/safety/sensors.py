"""Sensor screening of the four level channels: which readings are measurements this cycle.

Pure: no I/O, no clock. What the channels share: the last good levels (the measurement where it was
trusted, else the estimate) and their time, eq. (1) run one period from them with the flows the pumps
really had, and the input's resolution. Each channel's own rules are qtsd.safety.channel's.
"""

from __future__ import annotations

import math

from qtsd.plant.physics import TankParameters, level_rates, plain_rates
from qtsd.plant.signals import OK, ChannelReading, convert_channels
from qtsd.safety.channel import CHANNEL_KEYS, ChannelScreen, screen_quiet
from qtsd.safety.plausible import SetAlarm


NOT_ANY, EVERY = (False,) * 4, (True,) * 4  # per channel: none, all


class SensorScreen:
    """The four channels' screens and the levels they are checked against."""

    def __init__(self, config, tanks: TankParameters, set_alarm: SetAlarm, events: list, active: dict):
        s = config.safety
        self.sensors = config.sensors  # the calibration, for the input's resolution in metres
        self.tanks = tanks
        self._walls_in = not (tanks.walls_removed[0] or tanks.walls_removed[1])  # eq. (1) by plain_rates
        self.max_check_s = 1.5 * config.controller.period_s  # the physics check spans one period
        self.channels = [ChannelScreen(i, s.stuck_cycles, s.level_jump_margin_m, self.max_check_s, tanks,
                                       set_alarm, events, active) for i in range(4)]
        self.best_m: list[float] | None = None  # last good level per tank (measurement, else estimate)
        self.best_t_s = 0.0
        self.restarted: tuple[bool, ...] = (False,) * 4  # this cycle trusts the channel again
        self.flows_m3s = None  # this cycle's applied flows when all were known, else None
        self._backs = tuple(c.back for c in self.channels)  # each channel's return check
        self._stucks = tuple(c.stuck for c in self.channels)  # each channel's stuck check
        # Per channel, as the last screen left them: its raw reading changed (a run of equal ones starts),
        # and found stuck. Before any screen: no reading yet, so none repeats and none is stuck.
        self.run_start: tuple[bool, ...] = EVERY
        self.stuck_now: tuple[bool, ...] = NOT_ANY
        self._active = active  # the register's active alarms (screen_quiet's cycle has none of the channels')

    def screen(self, t_s: float, raw_v, reading: ChannelReading, applied_flows_m3s,
               resolution_v: float | None = None) -> tuple[float, ...]:
        """The levels the estimator may use this cycle: NaN for a channel that is not a measurement.

        Written out for the two pumps and the four channels, not as loops, any() and all(): this runs every
        cycle, and a Python call costs as much as the arithmetic."""
        dt = t_s - self.best_t_s
        if self.best_m is not None and dt > self.max_check_s:
            # A late cycle (an overrun, a stalled machine): one Euler step over that long is no
            # prediction. Start the check afresh from this reading instead of calling it a jump.
            self.best_m = None
        if dt < 0.0:
            dt = 0.0
        best, inf = self.best_m, math.inf
        flows_known = False
        if applied_flows_m3s is not None:
            q_a, q_b = applied_flows_m3s
            flows_known = -inf < q_a < inf and -inf < q_b < inf
        self.flows_m3s = flows = applied_flows_m3s if flows_known else None
        predicted = None
        if best is not None and flows_known:
            # One Euler step of eq. (1), within 0 and the top: within a few tenths of a mm of RK4 over a
            # period, and bounded where RK4 with a 4 s step is not (the laminar band between coupled tanks).
            top = self.tanks.tank_height_m
            tanks = self.tanks
            r1, r2, r3, r4 = (plain_rates(best[0], best[1], best[2], best[3], q_a, q_b, tanks) if self._walls_in
                              else level_rates(applied_flows_m3s, tanks)(*best))
            # each b + r dt within [0, top], written out for the four tanks (a comprehension is a call)
            p1, p2, p3, p4 = best[0] + r1 * dt, best[1] + r2 * dt, best[2] + r3 * dt, best[3] + r4 * dt
            predicted = [0.0 if p1 < 0.0 else top if p1 > top else p1, 0.0 if p2 < 0.0 else top if p2 > top else p2,
                         0.0 if p3 < 0.0 else top if p3 > top else p3, 0.0 if p4 < 0.0 else top if p4 > top else p4]
        s1, s2, s3, s4 = self._stucks
        same = (raw_v[0] == s1.last_raw_v, raw_v[1] == s2.last_raw_v, raw_v[2] == s3.last_raw_v,
                raw_v[3] == s4.last_raw_v)
        step_m = self.resolution_m(raw_v, reading, resolution_v) if same[0] or same[1] or same[2] or same[3] else None
        b1, b2, b3, b4 = self._backs
        lost = b1.lost or b2.lost or b3.lost or b4.lost
        status, levels, currents = reading.status, reading.levels_m, reading.currents_a
        if not (lost or same[0] or same[1] or same[2] or same[3]) and predicted is not None and self._quiet(reading):
            self.restarted, self.run_start, self.stuck_now = NOT_ANY, EVERY, NOT_ANY
            return screen_quiet(self.channels, raw_v, levels, predicted, best)
        refs = self.return_levels() if lost else None
        ctx = (t_s, best, flows, dt, step_m, predicted, refs)
        c1, c2, c3, c4 = self.channels
        h1, back1 = c1.screen(t_s, raw_v[0], same[0], status[0], levels[0], currents[0], ctx)
        h2, back2 = c2.screen(t_s, raw_v[1], same[1], status[1], levels[1], currents[1], ctx)
        h3, back3 = c3.screen(t_s, raw_v[2], same[2], status[2], levels[2], currents[2], ctx)
        h4, back4 = c4.screen(t_s, raw_v[3], same[3], status[3], levels[3], currents[3], ctx)
        self.restarted = (back1, back2, back3, back4)
        # a reading that differs from the last starts a run of equal ones (StuckCheck.repeats is 0)
        self.run_start = (not same[0], not same[1], not same[2], not same[3])
        self.stuck_now = (s1.stuck, s2.stuck, s3.stuck, s4.stuck)
        return (h1, h2, h3, h4)

    def _quiet(self, reading: ChannelReading) -> bool:
        """Every reading NE43 OK and finite, and none of the channels' alarms on: with every reading changed,
        no channel on its way back and a prediction, the cycle screen_quiet screens."""
        s1, s2, s3, s4 = reading.status
        h1, h2, h3, h4 = reading.levels_m
        inf = math.inf
        return (s1 == OK and s2 == OK and s3 == OK and s4 == OK and -inf < h1 < inf and -inf < h2 < inf
                and -inf < h3 < inf and -inf < h4 < inf and (not self._active or CHANNEL_KEYS.isdisjoint(self._active)))

    def return_levels(self) -> list[float]:
        """The levels a returning channel's check predicts from: each returning channel's reading before,
        the other tanks' last good levels (NaN where there is none)."""
        best = self.best_m
        return [c.back.ref_m if c.back.lost else (best[j] if best is not None else math.nan)
                for j, c in enumerate(self.channels)]

    def resolution_m(self, raw_v, reading: ChannelReading, resolution_v: float | None) -> list[float]:
        """The level step of one input step at each channel's reading (0 where unknown)."""
        if not resolution_v:
            return [0.0] * 4
        up = convert_channels([v + resolution_v for v in raw_v], self.sensors)
        return [abs(b - a) if math.isfinite(a) and math.isfinite(b) else 0.0
                for a, b in zip(reading.levels_m, up.levels_m)]

    def settle(self, t_s: float, screened_m, estimate_m) -> list[float]:
        """Keep the levels for next cycle's checks and return them: the measurement where it was trusted,
        else a returning channel's reading (it beats the model's guess), else the estimate."""
        inf = math.inf
        best = [h if -inf < h < inf else float(e) for h, e in zip(screened_m, estimate_m)]
        backs = self._backs
        if backs[0].lost or backs[1].lost or backs[2].lost or backs[3].lost:  # a channel on its way back after a loss
            best = [back.ref_m if back.lost and math.isfinite(back.ref_m) else h for back, h in zip(backs, best)]
        self.best_m, self.best_t_s = best, t_s
        return best
