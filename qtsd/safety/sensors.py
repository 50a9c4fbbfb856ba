"""Sensor screening of the four level channels: which readings are measurements this cycle.

Pure: no I/O, no clock. What the channels share: the last good levels (the measurement where it was
trusted, else the estimate) and their time, eq. (1) run one period from them with the flows the pumps
really had, and the input's resolution. Each channel's own rules are qtsd.safety.channel's.
"""

from __future__ import annotations

import math

from qtsd.plant.physics import TankParameters, level_derivatives
from qtsd.plant.signals import ChannelReading, convert_channels
from qtsd.safety.channel import ChannelScreen
from qtsd.safety.plausible import SetAlarm


class SensorScreen:
    """The four channels' screens and the levels they are checked against."""

    def __init__(self, config, tanks: TankParameters, set_alarm: SetAlarm, events: list, active: dict):
        s = config.safety
        self.sensors = config.sensors  # the calibration, for the input's resolution in metres
        self.tanks = tanks
        self.max_check_s = 1.5 * config.controller.period_s  # the physics check spans one period
        self.channels = [ChannelScreen(i, s.stuck_cycles, s.level_jump_margin_m, self.max_check_s, tanks,
                                       set_alarm, events, active) for i in range(4)]
        self.best_m: list[float] | None = None  # last good level per tank (measurement, else estimate)
        self.best_t_s = 0.0
        self.restarted: tuple[bool, ...] = (False,) * 4  # this cycle trusts the channel again
        self.flows_m3s = None  # this cycle's applied flows when all were known, else None
        self._backs = tuple(c.back for c in self.channels)  # each channel's return check

    def screen(self, t_s: float, raw_v, reading: ChannelReading, applied_flows_m3s,
               resolution_v: float | None = None) -> list[float]:
        """The levels the estimator may use this cycle: NaN for a channel that is not a measurement."""
        dt = t_s - self.best_t_s
        if self.best_m is not None and dt > self.max_check_s:
            # A late cycle (an overrun, a stalled machine): one Euler step over that long is no
            # prediction. Start the check afresh from this reading instead of calling it a jump.
            self.best_m = None
        best = self.best_m
        flows_known = applied_flows_m3s is not None and all(map(math.isfinite, applied_flows_m3s))
        self.flows_m3s = flows = applied_flows_m3s if flows_known else None
        predicted = None
        if best is not None and flows_known:
            # One Euler step of eq. (1): within a few tenths of a mm of RK4 over a period, and
            # bounded where RK4 with a 4 s step is not (the laminar band between coupled tanks).
            dt = max(dt, 0.0)
            top = self.tanks.tank_height_m
            rates = level_derivatives(best, applied_flows_m3s, self.tanks)
            predicted = [min(max(h + r * dt, 0.0), top) for h, r in zip(best, rates)]
        channels = self.channels
        same = [raw_v[i] == channels[i].stuck.last_raw_v for i in range(4)]
        step_m = self.resolution_m(raw_v, reading, resolution_v) if any(same) else None
        refs = self.return_levels() if self.any_lost() else None
        ctx = (t_s, best, flows, max(dt, 0.0), step_m, predicted, refs)
        out, restarted = [], []
        status, levels, currents = reading.status, reading.levels_m, reading.currents_a
        for i, channel in enumerate(channels):
            level, trusted = channel.screen(t_s, raw_v[i], same[i], status[i], levels[i], currents[i], ctx)
            out.append(level)
            restarted.append(trusted)
        self.restarted = tuple(restarted)
        return out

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
        best = [h if math.isfinite(h) else float(e) for h, e in zip(screened_m, estimate_m)]
        if self.any_lost():
            best = [back.ref_m if back.lost and math.isfinite(back.ref_m) else b for back, b in zip(self._backs, best)]
        self.best_m, self.best_t_s = best, t_s
        return best

    def any_lost(self) -> bool:
        """A channel is on its way back after a loss (written out: this runs twice a cycle)."""
        b = self._backs
        return b[0].lost or b[1].lost or b[2].lost or b[3].lost

    def stuck(self) -> list[bool]:
        """Per channel: found stuck (its readings since its run of equal readings began are retracted)."""
        return [c.stuck.stuck for c in self.channels]
