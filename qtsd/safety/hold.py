"""The graded response to ``model_gain_mismatch``: hold the flows of the last measured steady state.

Pure: no I/O, no clock. With the gain's sign wrong the controller drives the pumps the wrong way, but
the plant needs no controller to stay where it was: at fixed pump flows every tank settles by itself
(eq. (1): its outflow grows with its level). So instead of the safe flows, which drain the rig, the
pumps hold the flows of the last steady state the measurements confirmed. The plant goes back to
that steady state (or near it, if the plant changed since), within the level limits.

A steady state is confirmed by a block of STEADY_WINDOW_S in auto in which, every cycle,
- all four levels were measured and trusted (the levels the estimator was fed, never the estimate),
- every level was within the level limits (``[limits]`` level_min_m .. level_max_m),
- the flows the pumps had were known and both pumps running,
and at the end of which each level's least-squares slope over the block is below STEADY_RATE_M_S.
Its flows are the mean of what the pumps had over the block. Blocks follow one another (a sliding
window would cost more per cycle, for at most one block's delay).

No steady state confirmed yet (a run that began away from one, as config/scenarios/wrong-gain-sign.toml
does): the pumps hold the flows they had when the alarm came, which are within the flow limits.

While they hold, a trusted level outside the level limits ends the hold: the pumps get the safe
flows, latched with the alarm. A level that is not measured meanwhile is left to the blind-time
budget (qtsd.safety.blind), as in auto; trips stop the pumps they feed, as in auto. The operator's
manual mode clears the hold and its safe flows (qtsd.safety.layer).
"""

from __future__ import annotations

import math

STEADY_WINDOW_S = 120.0  # a block: two minutes, 30 cycles at 4 s
# Each level's slope over the block, at most: 0.02 mm/s (1.2 mm a minute). With 0.5 mm of noise the
# slope of 30 readings over 116 s is known to 0.0026 mm/s, so a steady tank passes; a tank still
# settling towards a point a few mm away (its time constant is a minute or two) does not.
STEADY_RATE_M_S = 2e-5


class SteadyStates:
    """The last steady state the trusted measurements confirmed: its time, levels and pump flows."""

    def __init__(self, level_min_m: float, level_max_m: float):
        self.level_min_m, self.level_max_m = level_min_m, level_max_m
        self.confirmed: tuple[float, tuple[float, ...], tuple[float, float]] | None = None  # t_s, levels, flows
        self._start()

    def _start(self) -> None:
        self._t0 = math.nan
        self._n = 0
        self._st = self._stt = 0.0  # sums of t and t^2, t from the block's first sample
        self._sh = [0.0] * 4  # sums of each level
        self._sth = [0.0] * 4  # sums of t * level
        self._sq = [0.0, 0.0]  # sums of each pump's flow

    def add(self, t_s: float, levels_m, flows_m3s, auto: bool) -> None:
        """One cycle: the trusted levels (NaN: not trusted) and the flows the pumps had since the last."""
        lo, hi = self.level_min_m, self.level_max_m
        h1, h2, h3, h4 = levels_m
        q1, q2 = flows_m3s if flows_m3s is not None else (math.nan, math.nan)
        # Written out, not as all(...): this runs every cycle. NaN compares False: not trusted, not known.
        if not (auto and 0.0 < q1 < math.inf and 0.0 < q2 < math.inf
                and lo <= h1 <= hi and lo <= h2 <= hi and lo <= h3 <= hi and lo <= h4 <= hi):
            self._start()
            return
        if not self._n:
            self._t0 = t_s
        t = t_s - self._t0
        self._n += 1
        self._st += t
        self._stt += t * t
        sh, sth = self._sh, self._sth  # written out for the four tanks: the loop cost more than the sums
        sh[0] += h1
        sh[1] += h2
        sh[2] += h3
        sh[3] += h4
        sth[0] += t * h1
        sth[1] += t * h2
        sth[2] += t * h3
        sth[3] += t * h4
        self._sq[0] += q1
        self._sq[1] += q2
        if t >= STEADY_WINDOW_S - 1e-9:
            self._judge(t_s)
            self._start()

    def _judge(self, t_s: float) -> None:
        n = self._n
        spread = n * self._stt - self._st * self._st
        if n < 3 or spread <= 0.0:
            return
        for i in range(4):
            slope = (n * self._sth[i] - self._st * self._sh[i]) / spread
            if abs(slope) > STEADY_RATE_M_S:
                return
        self.confirmed = (t_s, tuple(h / n for h in self._sh), (self._sq[0] / n, self._sq[1] / n))


class GainMismatchResponse:
    """What the pumps get while ``model_gain_mismatch`` stands, in auto."""

    def __init__(self, level_min_m: float, level_max_m: float):
        self.steady = SteadyStates(level_min_m, level_max_m)
        self.held_m3s: tuple[float, float] | None = None  # the flows held; None: not holding
        self.source = ""  # where the held flows come from, for the alarm's text
        self.ended: str | None = None  # latched: why the hold gave way to the safe flows

    def begin(self, flows_now_m3s) -> None:
        """The alarm came: choose the flows to hold. ``flows_now_m3s``: what the pumps had this cycle."""
        self.ended = None
        steady = self.steady.confirmed
        if steady is not None:
            t_s, levels, flows = steady
            self.held_m3s = flows
            self.source = (f"the flows of the steady state confirmed at t = {t_s:.0f} s (h1..h4 "
                           + " ".join(f"{h * 1e3:.1f}" for h in levels) + " mm)")
        elif flows_now_m3s is not None and all(q > 0.0 and math.isfinite(q) for q in flows_now_m3s):
            self.held_m3s = (float(flows_now_m3s[0]), float(flows_now_m3s[1]))
            self.source = "the flows the pumps had when the alarm came (no steady state had been confirmed)"
        else:
            self.held_m3s = None
            self.ended = "model_gain_mismatch: no steady state confirmed and the pumps' flows unknown"
            self.source = "none: no steady state was confirmed and the pumps' flows are unknown"

    def clear(self) -> None:
        """The operator took the pumps: no hold, no latched end of one."""
        self.held_m3s, self.ended, self.source = None, None, ""

    def decide(self, trusted_m) -> tuple[str | None, tuple[float, float] | None]:
        """(why the safe flows, None) once a trusted level has left the limits while holding (latched);
        else (None, the flows to hold)."""
        if self.ended is None and self.held_m3s is not None:
            lo, hi = self.steady.level_min_m, self.steady.level_max_m
            for i, h in enumerate(trusted_m or ()):
                if math.isfinite(h) and not lo <= h <= hi:
                    self.ended = (f"model_gain_mismatch: T{i + 1} at {h:.4f} m left the level limits "
                                  f"({lo}-{hi} m) while the pumps held their flows")
                    break
        if self.ended is not None:
            return self.ended, None
        return None, self.held_m3s
