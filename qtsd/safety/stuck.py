"""Stuck transmitter detection, one channel: a raw reading that repeats while eq. (1) says the level moved.

Pure: no I/O, no clock. A quiet tank at a steady state reads the same value for hours on a fine ADC,
so repetition alone proves nothing (NAMUR NE107 would call a frozen reading a "failure" only when the
process says it should have changed). The channel is stuck once its raw reading has repeated
``stuck_cycles`` times while eq. (1), run one period at a time from the frozen reading, says the level
moved by more than STUCK_STEPS steps of the input. Stuck latches until the reading changes.
"""

from __future__ import annotations

import math
from collections import deque

from qtsd.plant.physics import TankParameters, level_derivatives

# How far eq. (1) must say a tank moved, in input steps, before an unchanged reading is stuck: one
# step for the reading to change at all, one because the rate before the freeze is known only to a
# step, and three for the controller's dither: on noise-free readings the flows answer each one-step
# change of a reading by a few nl/s, which eq. (1) turns into up to 2.8 steps over 14 periods
# (measured over an hour at a steady state, ADCs of 10-16 bits, tests/runtime/test_cycle.py). A freeze
# during a setpoint step or a pump change moves a tank by hundreds of steps in that time.
STUCK_STEPS = 5.0
PARTNER = (1, 0, 3, 2)  # the tank each one shares a hole with: T1-T2, T3-T4


class StuckCheck:
    """One channel's stuck detection: its raw readings, and while they repeat, where eq. (1) says the
    level went since the reading last changed."""

    def __init__(self, channel: int, stuck_cycles: int, tanks: TankParameters):
        self.channel = channel
        self.stuck_cycles = stuck_cycles
        self.tanks = tanks
        self.last_raw_v = math.nan
        self.repeats = 0  # cycles the raw reading has repeated
        self.stuck = False  # latched until the reading changes
        # While the raw reading repeats: where eq. (1) says the level went since it last changed (a window
        # of stuck_cycles values), the levels and rate it started from, the rate the readings showed before,
        # and the cycles with a prediction.
        self._path: deque[float] | None = deque([0.0], maxlen=stuck_cycles)  # None: 0.0 alone, made when needed
        self._frozen_ref: tuple[list[float], float] | None = None
        self._ramp_m = 0.0
        self._predicted_cycles = 0
        self.history: deque[float] = deque(maxlen=stuck_cycles)  # the last readings, for the rate before a freeze

    def read(self, raw_v: float, same: bool, level_m: float, failed: bool, best_m, flows_m3s, dt_s: float,
             step_m) -> float:
        """One cycle's raw reading (``same``: equal to the last one). Updates ``stuck`` and returns how far
        eq. (1) says the tank moved over the unchanged readings (m). ``best_m``: the last good levels of
        every tank (None: none); ``flows_m3s``: the applied flows (None: unknown); ``step_m``: each
        channel's level step of one input step (None when no reading repeated)."""
        if not same:
            return self.changed(raw_v, level_m)
        self.last_raw_v = raw_v
        self.repeats += 1
        moved_m = self._moved(level_m, best_m, flows_m3s, dt_s, step_m)
        if not failed and self.repeats + 1 >= self.stuck_cycles:
            # Stuck only if the physics says it should have moved (or it cannot say: no prediction).
            limit_m = STUCK_STEPS * step_m[self.channel]
            self.stuck = self.stuck or moved_m > limit_m or self._predicted_cycles == 0
        return moved_m

    def changed(self, raw_v: float, level_m: float) -> float:
        """read() of a reading that differs from the last (most cycles, on a noisy transmitter): a new run
        of equal readings, over which nothing has moved yet (0.0, returned). Kept: the rate the readings
        showed before it, for a freeze in mid-ramp."""
        self.last_raw_v = raw_v
        self.repeats = 0
        self.stuck = False
        hist = self.history
        self._ramp_m = (level_m - hist[0]) / len(hist) if hist and -math.inf < level_m < math.inf else 0.0
        self._frozen_ref, self._predicted_cycles = None, 0
        self._path = None  # starts again at 0.0 when the reading next repeats
        return 0.0

    def _moved(self, level: float, best, flows_m3s, dt: float, step_m) -> float:
        """How far eq. (1) says the tank moved over the last ``stuck_cycles`` cycles of an unchanged reading.

        Not from the model's absolute rate, which carries the model's mismatch (a tank at a true
        steady state is not at one of the nominal model): eq. (1) is run one period at a time for
        this tank alone, from its frozen reading, and only the change of its rate since the reading
        froze counts. That change comes from the applied pump flows and from the level of the tank
        it shares a hole with; the latter counts only beyond STUCK_STEPS of its input, since a quantised
        reading of the neighbour alone would otherwise make a quiet tank move. The rate the
        readings showed over the cycles before the freeze is added (a freeze in mid-ramp).
        """
        i, path = self.channel, self._path
        if path is None:  # the first repeat of a new reading: the path from 0.0
            path = self._path = deque((0.0,), maxlen=self.stuck_cycles)
        partner = PARTNER[i]
        if flows_m3s is None or best is None or not math.isfinite(level) or not math.isfinite(best[partner]):
            return max(path) - min(path)  # no prediction this cycle
        if self._frozen_ref is None:
            levels = list(best)
            levels[i] = level
            self._frozen_ref = (levels, level_derivatives(levels, flows_m3s, self.tanks)[i])
            return max(path) - min(path)
        ref_levels, ref_rate = self._frozen_ref
        levels = list(ref_levels)
        levels[i] = ref_levels[i] + path[-1]
        moved = best[partner] - ref_levels[partner]
        deadband = STUCK_STEPS * step_m[partner]
        levels[partner] = ref_levels[partner] + math.copysign(max(abs(moved) - deadband, 0.0), moved)
        rate = level_derivatives(levels, flows_m3s, self.tanks)[i]
        self._predicted_cycles += 1
        path.append(path[-1] + (rate - ref_rate) * dt + self._ramp_m)
        return max(path) - min(path)
