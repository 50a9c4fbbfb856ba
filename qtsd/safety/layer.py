"""The safety layer: runs after the controller every cycle and has the last word on the pumps.

Pure: no I/O and no clock. The loop hands it the cycle's time, the reading and
what the controller and the operator asked for; it answers with what may be
fed to the estimator, what reaches the pumps, and the alarms, trips and
events that explain why.

Rules (thresholds in ``[safety]`` of the configuration):
- Sensor health per channel: NE43 failed or out of range, a raw value that
  repeats ``stuck_cycles`` times while eq. (1) says the level should have
  moved by more than a few steps of the input (a quiet tank at a steady
  state reads the same value for hours on a fine ADC; see ``_frozen``), or a
  reading that disagrees with the physics (eq. (1) run one period
  from the last good levels with the flows the pumps really had) by more than
  ``level_jump_margin_m``. Such a channel is never fed to the estimator; a
  jump that persists ``jump_hold_cycles`` is then accepted as the new level
  (a re-zeroed transmitter, a real step), with its alarm in the log. A bias
  smaller than the margin cannot be told from a level change by any check on
  one sensor. A channel that comes back after a loss (failed, out of range,
  stuck) is fed again only after RETURN_CHECK_CYCLES plausible readings in a
  row; that cycle its tank's estimate restarts from the measurement
  (``restarted``), keeping the disturbance estimate.
- High-high trip per tank on a measured level: stops every pump that feeds the
  tank, directly or through the tank that drains into it, and latches until an
  operator resets it below the trip level minus the deadband. A tank whose
  sensor is not usable is never judged on the estimate alone: its feeding
  pumps may run only for its blind-time budget, the time in which its last
  trusted level could reach the trip level with every inflow and no outflow
  (qtsd.safety.blind). When that runs out (or its estimate reaches the trip
  level) they stop (``trip_blind:Tn``): an interlock that holds while the tank
  cannot be seen and releases on its own once it is measured again below the
  trip level minus the deadband (measured at the trip level, it becomes a
  latched high-high trip). With no level measured at all, the whole plant goes
  to the safe state.
- High and low alarms per tank, with hysteresis; they warn and do not act.
- Whole-plant safe state (each pump to its configured safe flow): the operator
  asked for it, the driver failed, the cycle stalled, or the solver has failed
  ``solver_fallback_cycles`` cycles in a row.
- Model validity (qtsd.safety.gain): when the measured levels and pump flows of the
  last few minutes give the split's determinant 1 - gamma_a - gamma_b, and so the
  steady-state gain, the opposite sign to the model's, ``model_gain_mismatch`` is
  raised and latched. The controller would push the pumps the wrong way, so in auto
  they hold the flows of the last steady state the measurements confirmed (mode
  ``hold``; qtsd.safety.hold), and get the safe flows only once a trusted level
  leaves the level limits. Manual mode (the operator's flows, for the
  identification experiment) clears the latch; the check starts afresh.
- Every command is clamped to the flow limits; 0 (pump off) is the one value
  outside them that is allowed.
- Every alarm goes through the register (qtsd.safety.alarms): its ISA-18.2 state, so one
  whose cause cleared before anyone acknowledged it stays listed until an operator does.
  ``alarms`` holds the active ones.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

from qtsd.safety.alarms import AlarmRegister
from qtsd.safety.blind import BlindLevels
from qtsd.safety.gain import GainSignCheck
from qtsd.safety.hold import GainMismatchResponse
from qtsd.config import Config
from qtsd.plant.physics import level_derivatives
from qtsd.plant.signals import FAILED, OK, ChannelReading, convert_channels
from qtsd.mode import Mode

TANKS = ("T1", "T2", "T3", "T4")
PUMPS = ("A", "B")
JUMP_HOLD_CYCLES = 1  # a one-cycle spike is rejected; a step that stays is accepted the cycle after
CHANNELS = ("h1", "h2", "h3", "h4")
SENSOR_KEYS = {what: tuple(f"sensor_{what}:{c}" for c in CHANNELS)
               for what in ("failed", "out_of_range", "stuck", "implausible")}
HIGH_KEYS = tuple(f"high:{t}" for t in TANKS)
LOW_KEYS = tuple(f"low:{t}" for t in TANKS)
TREND_GAIN = 0.2  # how fast the physics check learns a tank's steady deviation from eq. (1), per cycle
# How far eq. (1) must say a tank moved, in input steps, before an unchanged reading is stuck: one
# step for the reading to change at all, one because the rate before the freeze is known only to a
# step, and three for the controller's dither: on noise-free readings the flows answer each one-step
# change of a reading by a few nl/s, which eq. (1) turns into up to 2.8 steps over 14 periods
# (measured over an hour at a steady state, ADCs of 10-16 bits, tests/test_cycle.py). A freeze
# during a setpoint step or a pump change moves a tank by hundreds of steps in that time.
STUCK_STEPS = 5.0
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


@dataclass
class Decision:
    flows_m3s: tuple[float, float]  # what the pumps get this cycle
    mode: Mode  # auto | manual | safe: what actually decided the outputs (the cycle adds safe_unconfirmed)
    alarms: list[str]
    trips: list[str]
    events: list[tuple[str, str]] = field(default_factory=list)  # (kind, detail) that happened this cycle


class SafetyLayer:
    def __init__(self, config: Config):
        self.config = config
        s, lim = config.safety, config.limits
        self.rules = s
        self.flow_min_m3s, self.flow_max_m3s = lim.flow_min_m3s, lim.flow_max_m3s
        self.safe_flows_m3s = tuple(s.safe_flows_m3s)
        self.tanks = config.model.tanks()  # the controller's model: the best physics qtsd knows
        self._max_check_s = 1.5 * config.controller.period_s  # the physics check spans one period
        self.feeders = feeding_pumps(config.model.gamma_a, config.model.gamma_b)
        self.trips: set[int] = set()  # latched tank indices
        self._pending: list[tuple[str, str]] = []
        self.register = AlarmRegister(lambda e: self._pending.append(e))  # each alarm's ISA-18.2 state
        self.alarms: dict[str, str] = self.register.active  # active alarm -> why
        # _set(key, active, detail): raise or clear alarm ``key``; the register keeps its state and makes
        # its changes events. ``detail`` (a string, or a function giving one: formatted only when the alarm
        # is on, since most alarms are off in most cycles) says why. Bound, not wrapped: ~40 calls a cycle.
        self._set = self.register.set
        self._last_raw = [math.nan] * 4
        self._repeats = [0] * 4
        # Per channel, while its raw reading repeats: where eq. (1) says the level went since the
        # reading last changed (a window of stuck_cycles values), the levels and rate it started from,
        # the rate the readings showed before, and the cycles with a prediction.
        n = s.stuck_cycles
        self._predicted_path = [deque([0.0], maxlen=n) for _ in range(4)]
        self._frozen_ref: list[tuple | None] = [None] * 4  # (levels, rate) when the prediction began
        self._ramp_m = [0.0] * 4
        self._predicted_cycles = [0] * 4
        self._history = [deque(maxlen=n) for _ in range(4)]  # the last readings, for the rate before a freeze
        self._stuck = [False] * 4  # latched until the reading changes
        self.run_start = [True] * 4  # the raw reading changed this cycle
        self.blind = BlindLevels(config.model.tank_areas_m2, config.model.gamma_a, config.model.gamma_b,
                                 config.model.tank_height_m)
        self._blind_trips: set[int] = set()
        self._tracking = False  # track_blind has run: the blind bounds are current
        self.measured_m: list[float] | None = None  # the levels fed to the estimator last cycle (NaN: not measured)
        self.period_s = config.controller.period_s
        self._held = [0] * 4  # cycles a jump has been held back
        self._jump_ref_m: list[float | None] = [None] * 4  # the reading a held jump jumped to
        self._mismatch = [False] * 4  # the tank keeps drifting from the physics: a flow fault
        self._trend_m = [0.0] * 4  # learnt per-cycle deviation of each tank from eq. (1)
        self._best_m: list[float] | None = None  # last good level per tank (measurement, else estimate)
        self._best_t_s = 0.0
        self.last_levels_m: list[float] | None = None  # what the last cycle judged trips and alarms on
        self._diverged = 0
        self._fallbacks = 0
        self._gain = GainSignCheck(self.tanks, config.controller.period_s)
        self._gain_mismatch: str | None = None  # latched: why the model's gain sign is contradicted
        self._gain_response = GainMismatchResponse(config.limits.level_min_m, config.limits.level_max_m)
        self._trusted_m = None  # this cycle's trusted levels (NaN: not), what the hold is judged on
        self._auto = True  # the last decide was in auto: only then is the rig as the model has it
        # Channels coming back (RETURN_CHECK_CYCLES): lost since they failed or froze, the checks passed
        # in a row since, the reading before and its time, and whether it was stuck (it must move).
        self._lost = [False] * 4
        self._checks = [0] * 4
        self._return_ref_m = [math.nan] * 4
        self._return_t_s = [math.nan] * 4
        self._return_step_m = [math.nan] * 4  # how far the reading before moved from the one before it
        self._was_stuck = [False] * 4
        self.restarted = (False,) * 4  # this cycle trusts the channel again: its estimate restarts from it

    # -- sensors ------------------------------------------------------------

    def screen(self, t_s: float, raw_v, reading: ChannelReading, applied_flows_m3s,
               resolution_v: float | None = None) -> tuple[float, ...]:
        """The levels the estimator may use this cycle: NaN for a channel that is not a measurement.

        ``resolution_v``: the smallest step of an input reading, in shunt volts (the driver's ADC;
        see qtsd.runtime.cycle.input_resolution_v). None: unknown, and any predicted movement counts.
        """
        s = self.rules
        self.register.now_s = t_s
        predicted = None
        dt = t_s - self._best_t_s
        if self._best_m is not None and dt > self._max_check_s:
            # A late cycle (an overrun, a stalled machine): one Euler step over that long is no
            # prediction. Start the check afresh from this reading instead of calling it a jump.
            self.forget_levels()
        if self._best_m is not None and applied_flows_m3s is not None and all(map(math.isfinite, applied_flows_m3s)):
            # One Euler step of eq. (1): within a few tenths of a mm of RK4 over a period, and
            # bounded where RK4 with a 4 s step is not (the laminar band between coupled tanks).
            dt = max(dt, 0.0)
            top = self.tanks.tank_height_m
            rates = level_derivatives(self._best_m, applied_flows_m3s, self.tanks)
            predicted = [min(max(h + r * dt, 0.0), top) for h, r in zip(self._best_m, rates)]
        same = [raw_v[i] == self._last_raw[i] for i in range(4)]
        step_m = self._resolution_m(raw_v, reading, resolution_v) if any(same) else None
        flows_known = applied_flows_m3s is not None and all(map(math.isfinite, applied_flows_m3s))
        refs = self._return_levels() if any(self._lost) else None
        restarted = [False] * 4
        out = []
        for i in range(4):
            name = CHANNELS[i]
            status, level, raw = reading.status[i], reading.levels_m[i], raw_v[i]
            self._repeats[i] = self._repeats[i] + 1 if same[i] else 0
            self._last_raw[i] = raw
            self.run_start[i] = not same[i]
            moved_m = self._frozen(i, same[i], level, applied_flows_m3s if flows_known else None, max(dt, 0.0), step_m)
            current_ma = reading.currents_a[i] * 1e3
            self._set(SENSOR_KEYS["failed"][i], status == FAILED,
                      lambda: f"{name} loop current {current_ma:.2f} mA: NE43 failed sensor or wire")
            self._set(SENSOR_KEYS["out_of_range"][i], status not in (OK, FAILED),
                      lambda: f"{name} loop current {current_ma:.2f} mA: outside 3.8-20.5 mA")
            repeats = self._repeats[i] + 1
            if not same[i]:
                self._stuck[i] = False
            elif status != FAILED and repeats >= s.stuck_cycles:
                # Stuck only if the physics says it should have moved (or it cannot say: no prediction).
                limit_m = STUCK_STEPS * step_m[i]
                self._stuck[i] = self._stuck[i] or moved_m > limit_m or self._predicted_cycles[i] == 0
            stuck = self._stuck[i]
            self._set(SENSOR_KEYS["stuck"][i], stuck,
                      lambda: f"{name} has read exactly {raw!r} V for {repeats} cycles while eq. (1) says the "
                              f"level moved by {moved_m * 1e3:.3f} mm (the input resolves {step_m[i] * 1e3:.4f} mm)")
            usable = status == OK and math.isfinite(level) and not stuck
            held = False
            if not usable:
                self._lose(i, stuck)
            elif self._lost[i]:
                self._jump_ref_m[i] = None
                trusted = self._returning(i, t_s, level, not same[i], refs,
                                          applied_flows_m3s if flows_known else None)
                restarted[i] = trusted
                if status == OK and math.isfinite(level):
                    self._history[i].append(level)
                out.append(level if trusted else math.nan)
                self._set(SENSOR_KEYS["implausible"][i], False, "")
                continue
            if usable and predicted is not None:
                held = self._check_physics(i, level, predicted[i], learn=not same[i])
            else:
                self._jump_ref_m[i] = None
            expected = predicted[i] if predicted else math.nan
            self._set(SENSOR_KEYS["implausible"][i], held,
                      lambda: f"{name} jumped to {level:.4f} m, the physics says {expected:.4f} m")
            out.append(level if usable and not held else math.nan)
            if status == OK and math.isfinite(level):
                self._history[i].append(level)
        self.restarted = tuple(restarted)
        self._check_gain(t_s, out, applied_flows_m3s if flows_known else None)
        return tuple(out)

    def _lose(self, i: int, stuck: bool = False) -> None:
        """Channel i is not a measurement (failed, out of range, stuck): when it reads
        again it must pass RETURN_CHECK_CYCLES checks before it is trusted."""
        self._lost[i] = True
        self._checks[i] = 0
        self._return_ref_m[i] = self._return_step_m[i] = math.nan
        self._was_stuck[i] = self._was_stuck[i] or stuck

    def _return_levels(self) -> list[float]:
        """The levels a returning channel's check predicts from: each returning channel's reading before,
        the other tanks' last good levels (NaN where there is none)."""
        best = self._best_m
        return [self._return_ref_m[j] if self._lost[j] else (best[j] if best is not None else math.nan)
                for j in range(4)]

    def _returning(self, i: int, t_s: float, level: float, moved: bool, refs, flows_m3s) -> bool:
        """One reading of a channel coming back: True when it has now passed RETURN_CHECK_CYCLES checks
        in a row (see there), so it is trusted again from this cycle on."""
        dt = t_s - self._return_t_s[i]
        ok = (flows_m3s is not None and all(map(math.isfinite, refs)) and 0.0 < dt <= self._max_check_s
              and (moved or not self._was_stuck[i]))
        margin = self.rules.level_jump_margin_m
        if ok:
            rate = level_derivatives(refs, flows_m3s, self.tanks)[i]
            physics = min(max(refs[i] + rate * dt, 0.0), self.tanks.tank_height_m) + self._trend_m[i]
            # eq. (1) from the reading before; or, where eq. (1) cannot explain the tank (a valve that
            # moved, a leak: real water, as flow_mismatch has it), on as it moved the cycle before
            ok = abs(level - physics) <= margin or abs(level - refs[i] - self._return_step_m[i]) <= margin
        self._checks[i] = self._checks[i] + 1 if ok else 0
        ref = self._return_ref_m[i]
        self._return_step_m[i] = level - ref if 0.0 < dt <= self._max_check_s else math.nan  # NaN if ref is
        self._return_ref_m[i], self._return_t_s[i] = level, t_s
        if self._checks[i] < RETURN_CHECK_CYCLES:
            return False
        self._lost[i] = self._was_stuck[i] = False
        self._pending.append(("sensor_trusted", f"{CHANNELS[i]} reads again and followed eq. (1) for "
                                                f"{RETURN_CHECK_CYCLES} cycles: trusted again at {level:.4f} m; "
                                                f"the estimate of {TANKS[i]} restarts from it"))
        return True

    def _check_gain(self, t_s: float, levels_m, flows_m3s) -> None:
        """The model-validity rule (qtsd.safety.gain) on this cycle's trusted levels. Not in manual
        mode: the identification experiments shut outlets and take walls out."""
        self._trusted_m = levels_m
        self._gain_response.steady.add(t_s, levels_m, flows_m3s, self._auto)
        if not self._auto or any(self._mismatch) or self._best_m is None:  # also a leak, a valve, a late cycle
            self._gain.restart()
            if not self._auto:
                return
        if self._gain.add(t_s, levels_m, flows_m3s) and self._gain_mismatch is None:
            gamma_a, gamma_b, det, _ = self._gain.last
            response = self._gain_response
            response.begin(flows_m3s)
            held = response.held_m3s
            action = (f"in auto the pumps hold {held[0] * 1e6:.2f} / {held[1] * 1e6:.2f} ml/s, {response.source}, "
                      f"and get the safe flows only if a level leaves the limits" if held is not None else
                      f"in auto the pumps get the safe flows ({response.source})")
            self._gain_mismatch = (
                f"over the last {self._gain.window} cycles the measured levels and flows give the split "
                f"gamma_a {gamma_a:.2f}, gamma_b {gamma_b:.2f}: 1 - gamma_a - gamma_b = {det:+.2f}, the model's is "
                f"{self._gain.model_det:+.2f}. The controller would drive the pumps the wrong way: {action}. "
                f"Identify gamma (qtsd ctl experiment steady-states, qtsd identify) and restart")
        self._set("model_gain_mismatch", self._gain_mismatch is not None, lambda: self._gain_mismatch)

    def _frozen(self, i: int, same: bool, level: float, flows_m3s, dt: float, step_m) -> float:
        """How far eq. (1) says tank i moved over the last ``stuck_cycles`` cycles of an unchanged reading.

        Not from the model's absolute rate, which carries the model's mismatch (a tank at a true
        steady state is not at one of the nominal model): eq. (1) is run one period at a time for
        tank i alone, from its frozen reading, and only the change of its rate since the reading
        froze counts. That change comes from the applied pump flows and from the level of the tank
        it shares a hole with; the latter counts only beyond STUCK_STEPS of its input, since a quantised
        reading of the neighbour alone would otherwise make a quiet tank move. The rate the
        readings showed over the cycles before the freeze is added (a freeze in mid-ramp).
        """
        path = self._predicted_path[i]
        if not same:
            path.clear()
            path.append(0.0)
            hist = self._history[i]
            self._ramp_m[i] = (level - hist[0]) / len(hist) if hist and math.isfinite(level) else 0.0
            self._frozen_ref[i], self._predicted_cycles[i] = None, 0
            return 0.0
        best = self._best_m
        partner = (1, 0, 3, 2)[i]
        if flows_m3s is None or best is None or not math.isfinite(level) or not math.isfinite(best[partner]):
            return max(path) - min(path)  # no prediction this cycle
        if self._frozen_ref[i] is None:
            levels = list(best)
            levels[i] = level
            self._frozen_ref[i] = (levels, level_derivatives(levels, flows_m3s, self.tanks)[i])
            return max(path) - min(path)
        ref_levels, ref_rate = self._frozen_ref[i]
        levels = list(ref_levels)
        levels[i] = ref_levels[i] + path[-1]
        moved = best[partner] - ref_levels[partner]
        deadband = STUCK_STEPS * step_m[partner]
        levels[partner] = ref_levels[partner] + math.copysign(max(abs(moved) - deadband, 0.0), moved)
        rate = level_derivatives(levels, flows_m3s, self.tanks)[i]
        self._predicted_cycles[i] += 1
        path.append(path[-1] + (rate - ref_rate) * dt + self._ramp_m[i])
        return max(path) - min(path)

    def _resolution_m(self, raw_v, reading: ChannelReading, resolution_v: float | None) -> list[float]:
        """The level step of one input step at each channel's reading (0 where unknown)."""
        if not resolution_v:
            return [0.0] * 4
        up = convert_channels([v + resolution_v for v in raw_v], self.config.sensors)
        return [abs(b - a) if math.isfinite(a) and math.isfinite(b) else 0.0
                for a, b in zip(reading.levels_m, up.levels_m)]

    def _check_physics(self, i: int, level: float, physics: float, learn: bool = True) -> bool:
        """True when channel i is held back this cycle as a jump the physics cannot explain.

        The prediction is eq. (1) plus a slowly learnt per-tank trend (model
        mismatch, a small leak), so only sudden changes stand out. A sensor
        step moves the reading once and then follows the physics from its new
        value: held for a few cycles, then accepted. A pump that stops
        delivering or a new leak keeps the reading drifting every cycle: that
        is real water, so it is fed to the estimator and alarmed (and the trend
        is not learnt while it lasts, so the alarm clears when the flow comes back). Nor is it learnt
        from a reading that did not change: that may be a frozen transmitter.
        """
        margin = self.rules.level_jump_margin_m
        predicted = physics + self._trend_m[i]
        off = level - predicted
        t = TANKS[i]
        if self._mismatch[i]:
            if abs(off) <= margin:
                self._mismatch[i] = False
                self._set(f"flow_mismatch:{t}", False, "")
            return False
        ref = self._jump_ref_m[i]
        if ref is None:
            if abs(off) <= margin:
                if learn:
                    self._trend_m[i] += TREND_GAIN * off
                return False
            self._jump_ref_m[i], self._held[i] = level, 1
            return True
        step = physics - self._best_m[i]  # what the physics moved the tank by this period
        off_ref = level - (ref + step + self._trend_m[i])
        if abs(off) <= margin:  # a one-cycle glitch
            self._jump_ref_m[i] = None
            return False
        if abs(off_ref) > margin and (off_ref > 0) == (off > 0):  # drifting on: a flow, not a sensor
            self._jump_ref_m[i] = None
            self._mismatch[i] = True
            self._set(f"flow_mismatch:{t}", True, self._mismatch_cause(i, off_ref))
            return False
        self._jump_ref_m[i], self._held[i] = level, self._held[i] + 1
        if self._held[i] <= JUMP_HOLD_CYCLES:
            return True
        self._jump_ref_m[i] = None
        self._pending.append(("alarm", f"h{i + 1} stepped {off * 1e3:+.1f} mm away from the physics and stayed: "
                                       f"accepted as the new level after {JUMP_HOLD_CYCLES} cycles; "
                                       f"check the transmitter"))
        return False

    def _mismatch_cause(self, i: int, off: float) -> str:
        t = TANKS[i]
        slower = off < 0
        direct = {0: 0, 2: 1}.get(i)  # T1 and T3 are fed by one pump and nothing else
        if direct is not None and slower:
            return (f"{t} fills {-off * 1e3:.1f} mm per cycle slower than pump {PUMPS[direct]}'s commanded flow "
                    f"allows: the pump does not deliver, or {t} leaks")
        return f"{t} moves {off * 1e3:+.1f} mm per cycle away from what it did before: a leak, a valve or a pump"

    def settle(self, t_s: float, screened_m, estimate_m) -> bool:
        """After the controller: keep the levels for next cycle's physics check.

        They are the measurement where it was trusted, else the estimate; they
        are also what trips and alarms are judged on (``last_levels_m``).

        Returns True when the estimate has diverged from the measurements for
        ``divergence_cycles`` cycles: the loop then reinitialises the estimator.
        """
        best = [h if math.isfinite(h) else float(e) for h, e in zip(screened_m, estimate_m)]
        if any(self._lost):  # a channel being checked on its way back: its reading beats the model's guess
            best = [r if self._lost[i] and math.isfinite(r) else b
                    for i, (r, b) in enumerate(zip(self._return_ref_m, best))]
        self._best_m, self._best_t_s = best, t_s
        self.last_levels_m = best
        worst = max((abs(h - e) for h, e in zip(screened_m, estimate_m) if math.isfinite(h)), default=0.0)
        self._diverged = self._diverged + 1 if worst > self.rules.divergence_m else 0
        if self._diverged >= self.rules.divergence_cycles:
            self._diverged = 0
            self._pending.append(("controller_reset", f"estimate {worst * 1e3:.1f} mm from the measurements for "
                                                     f"{self.rules.divergence_cycles} cycles: reinitialised"))
            return True
        return False

    def track_blind(self, t_s: float, fed_m, flows_m3s, fresh: bool = True) -> None:
        """After screening (or a failed read, ``fresh`` False, ``fed_m`` all NaN): bring the bounds on
        the unmeasured levels to t_s. ``flows_m3s``: upper bounds on what the pumps delivered since the
        last cycle (the applied flows; after a failed write, the larger of the last acknowledged and the
        failed command)."""
        self.register.now_s = t_s
        if not fresh:
            # A failed read is the DAQ's, not the transmitters': their readings when it answers again
            # are taken as after a late cycle (the physics check starts afresh from them), not confirmed.
            self.restarted = (False,) * 4
        run_start = self.run_start if fresh else [False] * 4
        retract = self._stuck if fresh else [False] * 4
        self.blind.update(t_s, fed_m, run_start, retract, flows_m3s)
        self.measured_m = [float(h) for h in fed_m]
        self._tracking = True

    def forget_levels(self) -> None:
        """No trustworthy levels (the DAQ failed): the next reading starts the physics check afresh,
        and no trip can be reset until a reading says the tank is back down."""
        self._best_m = None
        self.last_levels_m = None

    # -- outputs ------------------------------------------------------------

    def decide(self, mode: str, requested_m3s, levels_m, solver_failed: bool, forced_safe: str | None = None
               ) -> Decision:
        """What reaches the pumps. ``requested_m3s`` comes from the controller (auto) or the operator
        (manual); ``levels_m`` are the levels to judge trips and alarms on (NaN where unknown)."""
        s = self.rules
        self._fallbacks = self._fallbacks + 1 if solver_failed else 0
        self._set("solver_fallback", solver_failed, lambda: f"QP not solved for {self._fallbacks} cycle(s)")
        for i, h in enumerate(levels_m):
            if not math.isfinite(h):
                continue
            t, hi, lo = TANKS[i], s.high_alarm_m[i], s.low_alarm_m[i]
            hi_key, lo_key = HIGH_KEYS[i], LOW_KEYS[i]
            hi_on, lo_on = hi_key in self.alarms, lo_key in self.alarms
            self._set(hi_key, h >= hi or (hi_on and h > hi - s.alarm_deadband_m),
                      lambda: f"{t} at {h:.4f} m, high alarm {hi} m")
            self._set(lo_key, h <= lo or (lo_on and h < lo + s.alarm_deadband_m),
                      lambda: f"{t} at {h:.4f} m, low alarm {lo} m")
            measured = self._is_measured(i)
            if h >= s.trip_level_m[i] and (i not in self.trips or (measured and i in self._blind_trips)):
                # On a measured level: latched until reset. On the estimate of a tank that is not
                # measured: an interlock, as the blind budget's (released on a measured level).
                self.trips.add(i)
                pumps = ", ".join(PUMPS[j] for j in self.feeders[i])
                if measured:
                    self._blind_trips.discard(i)
                    self._pending.append(("trip", f"{t} at {h:.4f} m >= trip level {s.trip_level_m[i]} m: "
                                                  f"pump(s) {pumps} stopped until an operator resets the trip"))
                else:
                    self._blind_trips.add(i)
                    self._pending.append(("trip", f"trip_blind:{t}: {t} not measured, its estimate {h:.4f} m >= "
                                                  f"trip level {s.trip_level_m[i]} m: pump(s) {pumps} stopped "
                                                  f"until it is measured below {s.trip_level_m[i] - s.trip_deadband_m:.4f} m"))
            elif i in self._blind_trips and measured and h < s.trip_level_m[i] - s.trip_deadband_m:
                self._release_blind_trip(i, h)
        self._auto = mode == Mode.AUTO
        if mode == Mode.MANUAL and self._gain_mismatch is not None:
            self._gain_mismatch = None  # the operator took the pumps: judge afresh when auto returns
            self._gain.restart()
            self._gain_response.clear()
            self._set("model_gain_mismatch", False, "")
        if forced_safe is None and mode == Mode.SAFE:
            forced_safe = "operator selected the safe state"
        held = None  # model_gain_mismatch: the flows held instead of the controller's
        if forced_safe is None and mode == Mode.AUTO and self._gain_mismatch is not None:
            forced_safe, held = self._gain_response.decide(self._trusted_m)
        if forced_safe is None and held is None and self._fallbacks >= s.solver_fallback_cycles:
            forced_safe = f"QP failed {self._fallbacks} cycles in a row"
        if forced_safe is None and self._tracking and all(b is not None for b in self.blind.bound_m):
            forced_safe = "no level channel is measured"
        self._set("safe_state", forced_safe is not None, forced_safe or "")
        if forced_safe is not None:
            flows, mode = list(self.safe_flows_m3s), Mode.SAFE
        elif held is not None:
            flows, mode = [self._clamp(q, j) for j, q in enumerate(held)], Mode.HOLD
        else:
            flows = [self._clamp(q, j) for j, q in enumerate(requested_m3s)]
        for i in self.trips:
            for j in self.feeders[i]:
                flows[j] = 0.0
        if self._tracking:
            self._spend_blind_budget(flows)
        for i in range(4):
            self._set(f"trip_blind:{TANKS[i]}", i in self._blind_trips,
                      lambda: f"{TANKS[i]} was tripped while its level was not measured: its pumps are stopped "
                              f"until it is measured again below {s.trip_level_m[i] - s.trip_deadband_m:.4f} m")
        events, self._pending = self._pending, []
        return Decision((flows[0], flows[1]), mode, sorted(self.alarms), self.trip_names(), events)

    def _is_measured(self, i: int) -> bool:
        """Tank i's level this cycle is a trusted measurement (fed to the estimator). Before any
        track_blind (the layer used on its own), every finite level given to decide counts."""
        return self.measured_m is None or math.isfinite(self.measured_m[i])

    def _release_blind_trip(self, i: int, level_m: float) -> None:
        """A blind interlock gives its pumps back: the tank is measured again (its channel passed
        RETURN_CHECK_CYCLES checks) below the trip level minus the deadband."""
        self.trips.discard(i)
        self._blind_trips.discard(i)
        s, pumps = self.rules, ", ".join(PUMPS[j] for j in self.feeders[i])
        self._pending.append(("trip_released", f"trip_blind:{TANKS[i]} released: {TANKS[i]} is measured again at "
                                               f"{level_m:.4f} m, below {s.trip_level_m[i] - s.trip_deadband_m:.4f} m "
                                               f"(trip level minus deadband): pump(s) {pumps} given back"))

    def _spend_blind_budget(self, flows: list[float]) -> None:
        """Stop the pumps feeding a blind tank once its budget is less than a period: at the flows they
        would get, its bound would pass the trip level before the next cycle can act. ``flows`` is
        changed in place."""
        bounds, s = self.blind.bound_m, self.rules
        budget: list[float | None] = [None] * 4
        tripped = True
        while tripped:  # a trip stops pumps, which only slows the other tanks: repeat until none trips
            tripped = False
            for i in range(4):
                if bounds[i] is None or i in self.trips:
                    continue
                rate = self.blind.rise_rate_m_s(i, flows)
                room = s.trip_level_m[i] - bounds[i]
                budget[i] = max(room, 0.0) / rate if rate > 0 else math.inf
                if room > rate * self.period_s or not any(flows[j] > 0 for j in self.feeders[i]):
                    continue  # budget left, or no pump to stop (a tank above may still drain into it)
                self.trips.add(i)
                self._blind_trips.add(i)
                tripped = True
                for j in self.feeders[i]:
                    flows[j] = 0.0
                pumps = ", ".join(PUMPS[j] for j in self.feeders[i])
                since = self.blind.since_s[i]
                self._pending.append(("trip", f"trip_blind:{TANKS[i]}: {TANKS[i]} not measured since t={since:g} s; "
                                              f"with every inflow and no outflow it may be at {bounds[i]:.4f} m, "
                                              f"trip level {s.trip_level_m[i]} m: pump(s) {pumps} stopped until "
                                              f"it is measured again below "
                                              f"{s.trip_level_m[i] - s.trip_deadband_m:.4f} m"))
        for i in range(4):
            b, left = bounds[i], budget[i]
            self._set(f"blind:{TANKS[i]}", b is not None,
                      lambda: f"{TANKS[i]} not measured: at most {b:.4f} m; "
                              + ("its pumps are stopped by a trip" if left is None else
                                 "no inflow now" if left == math.inf else
                                 f"its pumps may run {left:.0f} s more at these flows"))

    def trip_names(self) -> list[str]:
        """The latched trips, as the log and the status reply name them."""
        return [f"trip_blind:{TANKS[i]}" if i in self._blind_trips else f"high_high:{TANKS[i]}"
                for i in sorted(self.trips)]

    def _clamp(self, q: float, pump: int) -> float:
        if not math.isfinite(q):
            return self.safe_flows_m3s[pump]
        if q == 0.0:
            return 0.0  # pump off
        return min(max(q, self.flow_min_m3s), self.flow_max_m3s)

    # -- operator -----------------------------------------------------------

    def reset_trip(self, tank: str | None, levels_m=None) -> str:
        """Reset the latched trip of ``tank`` ("T1".."T4", None = all). Returns what was done or raises
        ValueError with the reason it was refused. ``levels_m``: the levels to judge on (default: the
        last cycle's measurements; a tank that is not measured cannot be reset)."""
        if levels_m is None:
            levels_m = self.measured_m if self.measured_m is not None else self.last_levels_m
        wanted = sorted(self.trips) if tank is None else [TANKS.index(tank)] if tank in TANKS else None
        if wanted is None:
            raise ValueError(f"unknown tank {tank!r}: expected one of {', '.join(TANKS)}")
        if not wanted or (tank is not None and TANKS.index(tank) not in self.trips):
            raise ValueError(f"no latched trip on {tank or 'any tank'}")
        s = self.rules
        for i in wanted:
            below = s.trip_level_m[i] - s.trip_deadband_m
            h = levels_m[i] if levels_m is not None else math.nan
            if not math.isfinite(h):
                raise ValueError(f"{TANKS[i]} is not measured: a trip resets only on a measured level "
                                 f"below {below:.4f} m")
            if h >= below:
                raise ValueError(f"{TANKS[i]} is at {h:.4f} m: a trip resets only below {below:.4f} m")
        for i in wanted:
            self.trips.discard(i)
            self._blind_trips.discard(i)
        done = ", ".join(TANKS[i] for i in wanted)
        self._pending.append(("trip_reset", f"trip on {done} reset by the operator"))
        return f"trip on {done} reset"

    def set_alarm(self, key: str, active: bool, detail: str) -> None:
        """Alarms raised by the loop itself (driver, recorder, overrun)."""
        self._set(key, active, detail)

    def take_events(self) -> list[tuple[str, str]]:
        """The events raised since the last decide (by set_alarm after the outputs were written)."""
        events, self._pending = self._pending, []
        return events

    def acknowledge(self, alarm: str | None) -> list:
        """An operator acknowledges ``alarm`` (None: all): the events of the changes, for the caller to
        log now; ValueError naming the alarm when it waits for no acknowledgement."""
        return self.register.acknowledge(alarm)
