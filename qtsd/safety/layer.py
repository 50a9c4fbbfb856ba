"""The safety layer: runs after the controller every cycle and has the last word on the pumps.

Pure: no I/O and no clock. The loop hands it the cycle's time, the reading and
what the controller and the operator asked for; it answers with what may be
fed to the estimator, what reaches the pumps, and the alarms, trips and
events that explain why.

Rules (thresholds in ``[safety]`` of the configuration):
- Sensor health per channel: NE43 failed or out of range, a raw value that
  repeats ``stuck_cycles`` times while eq. (1) says the level should have
  moved by more than a few steps of the input (a quiet tank at a steady
  state reads the same value for hours on a fine ADC; qtsd.safety.stuck), or a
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

Each rule family is a part of its own (qtsd.safety's package docstring lists them); this module
composes them, in the order of a cycle, behind the one API the loop calls.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from qtsd.config import Config
from qtsd.plant.physics import TankParameters
from qtsd.plant.signals import ChannelReading
from qtsd.mode import Mode
from qtsd.safety.alarms import AlarmRegister, DataEvent
from qtsd.safety.blind import BlindLevels
from qtsd.safety.clamp import OutputClamp
from qtsd.safety.keys import (CHANNELS, PUMPS, SAFE_STATE, SENSOR_FAILED, SENSOR_IMPLAUSIBLE, SENSOR_OUT_OF_RANGE,
                              SENSOR_STUCK, SOLVER_FALLBACK, TANKS, AlarmKey)
from qtsd.safety.plausible import JUMP_HOLD_CYCLES, RETURN_CHECK_CYCLES, TREND_GAIN
from qtsd.safety.sensors import SensorScreen
from qtsd.safety.stuck import STUCK_STEPS
from qtsd.safety.trips import HIGH_KEYS, LOW_KEYS, Trips, feeding_pumps
from qtsd.safety.validity import ModelValidity

# The names this module has always given (qtsd.runtime, qtsd.service and the tests import them here).
__all__ = ["AlarmKey", "CHANNELS", "Decision", "HIGH_KEYS", "JUMP_HOLD_CYCLES", "LOW_KEYS", "PUMPS", "RETURN_CHECK_CYCLES",
           "SENSOR_KEYS", "STUCK_STEPS", "SafetyLayer", "TANKS", "TREND_GAIN", "feeding_pumps"]
ALL_MEASURED = [None] * 4  # the blind bounds when every tank is measured (BlindLevels.bound_m); never changed
NOT_ANY = (False,) * 4  # per channel: after a failed read, no reading changed and none is retracted
SENSOR_KEYS = {"failed": SENSOR_FAILED, "out_of_range": SENSOR_OUT_OF_RANGE, "stuck": SENSOR_STUCK,
               "implausible": SENSOR_IMPLAUSIBLE}


@dataclass
class Decision:
    """What the safety layer decided for one cycle's outputs."""

    flows_m3s: tuple[float, float]  # what the pumps get this cycle
    mode: str  # a Mode, auto | manual | safe | hold: what decided the outputs (the cycle adds safe_unconfirmed)
    alarms: list[str]
    trips: list[str]
    events: list[tuple[str, str]] = field(default_factory=list)  # (kind, detail) that happened this cycle


class _PartNames:
    """What the parts hold, under the names the layer has always given them (cycle.py, the daemon, the
    operator and the tests read them): read-only views, so the state lives in one place, the part."""

    config: Config
    register: AlarmRegister
    _sensors: SensorScreen
    _trips: Trips
    _outputs: OutputClamp

    @property
    def rules(self):
        """``[safety]`` of the configuration."""
        return self.config.safety

    @property
    def tanks(self) -> TankParameters:
        """The controller's model of the tanks, which the physics checks run."""
        return self._sensors.tanks

    @property
    def period_s(self) -> float:
        """The control period (s)."""
        return self._trips.period_s

    @property
    def flow_min_m3s(self) -> float:
        """The lower flow limit of a running pump (m3/s)."""
        return self._outputs.flow_min_m3s

    @property
    def flow_max_m3s(self) -> float:
        """The upper flow limit (m3/s)."""
        return self._outputs.flow_max_m3s

    @property
    def safe_flows_m3s(self) -> tuple[float, ...]:
        """Each pump's flow in the safe state (m3/s)."""
        return self._outputs.safe_flows_m3s

    @property
    def feeders(self) -> tuple[tuple[int, ...], ...]:
        """Per tank, the pumps that feed it (feeding_pumps)."""
        return self._trips.feeders

    @property
    def trips(self) -> set[int]:
        """The tanks (indices) whose feeding pumps a trip or a blind interlock stops."""
        return self._trips.tripped

    @property
    def alarms(self) -> dict[str, str]:
        """The active alarms -> why."""
        return self.register.active

    @property
    def restarted(self) -> tuple[bool, ...]:
        """Per channel: this cycle trusts it again, so its tank's estimate restarts from it."""
        return self._sensors.restarted

    @restarted.setter
    def restarted(self, value) -> None:
        self._sensors.restarted = tuple(value)

    @property
    def run_start(self) -> list[bool]:
        """Per channel: its raw reading changed this cycle."""
        return list(self._sensors.run_start)


class SafetyLayer(_PartNames):
    """The facade: the parts of the safety layer composed, in the order of a cycle (see the module's
    docstring for the rules): screen -> track_blind -> settle -> decide, with set_alarm and
    take_events for the loop's own alarms."""

    def __init__(self, config: Config):
        self.config = config
        self._pending: list = []  # the events since the last decide; every part appends to this one list
        self.register = AlarmRegister(self._pending.append)  # each alarm's ISA-18.2 state
        # _set(key, active, detail): raise or clear alarm ``key``; the register keeps its state and makes
        # its changes events. ``detail`` (a string, or a function giving one: formatted only when the alarm
        # is on, since most alarms are off in most cycles) says why. Bound, not wrapped: ~40 calls a cycle.
        self._set = self.register.set
        m, s = config.model, config.safety
        tanks = m.tanks()  # the controller's model: the best physics qtsd knows
        self._sensors = SensorScreen(config, tanks, self._set, self._pending, self.register.active)
        self.blind = BlindLevels(m.tank_areas_m2, m.gamma_a, m.gamma_b, m.tank_height_m)
        self._trips = Trips(s, feeding_pumps(m.gamma_a, m.gamma_b), config.controller.period_s, self._set,
                            self._pending, self.register.active)
        self._validity = ModelValidity(tanks, config.controller.period_s, config.limits.level_min_m,
                                       config.limits.level_max_m, self._set,
                                       self.register.active)
        self._outputs = OutputClamp(config.limits.flow_min_m3s, config.limits.flow_max_m3s, s.safe_flows_m3s)
        self._tracking = False  # track_blind has run: the blind bounds are current
        self.measured_m: list[float] | None = None  # the levels fed to the estimator last cycle (NaN: not measured)
        self.last_levels_m: list[float] | None = None  # what the last cycle judged trips and alarms on
        self._diverged = 0  # cycles in a row the estimate has been far from the measurements
        self._fallbacks = 0  # cycles in a row the QP has failed

    # -- sensors ------------------------------------------------------------

    def screen(self, t_s: float, raw_v, reading: ChannelReading, applied_flows_m3s,
               resolution_v: float | None = None) -> tuple[float, ...]:
        """The levels the estimator may use this cycle: NaN for a channel that is not a measurement.

        ``resolution_v``: the smallest step of an input reading, in shunt volts (the driver's ADC;
        see drivers.base.Driver.input_resolution_v). None: unknown, and any predicted movement counts.
        """
        self.register.now_s = t_s
        sensors = self._sensors
        if sensors.best_m is not None and t_s - sensors.best_t_s > sensors.max_check_s:
            self.forget_levels()  # a late cycle: the physics check starts afresh from this reading
        out = sensors.screen(t_s, raw_v, reading, applied_flows_m3s, resolution_v)
        c = sensors.channels
        broken = (c[0].jump.mismatch or c[1].jump.mismatch or c[2].jump.mismatch or c[3].jump.mismatch
                  or sensors.best_m is None)  # a tank drifts from the physics; a late cycle
        self._validity.add(t_s, out, sensors.flows_m3s, broken)
        return out  # a tuple already

    def settle(self, t_s: float, screened_m, estimate_m) -> bool:
        """After the controller: keep the levels for next cycle's physics check.

        They are the measurement where it was trusted, else the estimate; they
        are also what trips and alarms are judged on (``last_levels_m``).

        Returns True when the estimate has diverged from the measurements for
        ``divergence_cycles`` cycles: the loop then reinitialises the estimator.
        """
        # The estimate as floats, once (the controller's is a numpy array, whose scalars cost more per operation)
        estimate_m = estimate_m.tolist() if hasattr(estimate_m, "tolist") else [float(e) for e in estimate_m]
        self.last_levels_m = self._sensors.settle(t_s, screened_m, estimate_m)
        rules = self.config.safety
        # The largest distance of the estimate from a trusted measurement, 0 with none: max() and abs()
        # written out (the first one, then any larger, as max() takes them; |h - e| is h - e or e - h,
        # exactly), since this runs every cycle.
        worst = None
        for h, e in zip(screened_m, estimate_m):
            if -math.inf < h < math.inf:
                d = h - e if h >= e else e - h
                if worst is None or d > worst:
                    worst = d
        if worst is None:
            worst = 0.0
        self._diverged = self._diverged + 1 if worst > rules.divergence_m else 0
        if self._diverged >= rules.divergence_cycles:
            self._diverged = 0
            self._pending.append(("controller_reset", f"estimate {worst * 1e3:.1f} mm from the measurements for "
                                                      f"{rules.divergence_cycles} cycles: reinitialised"))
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
            self._sensors.restarted = (False,) * 4
        sensors = self._sensors
        run_start = sensors.run_start if fresh else NOT_ANY
        retract = sensors.stuck_now if fresh else NOT_ANY
        self.measured_m = measured = list(map(float, fed_m))
        self.blind.update(t_s, measured, run_start, retract, flows_m3s)
        self._tracking = True

    def forget_levels(self) -> None:
        """No trustworthy levels (the DAQ failed): the next reading starts the physics check afresh,
        and no trip can be reset until a reading says the tank is back down."""
        self._sensors.best_m = None
        self.last_levels_m = None

    # -- outputs ------------------------------------------------------------

    def decide(self, mode: str, requested_m3s, levels_m, solver_failed: bool, forced_safe: str | None = None
               ) -> Decision:
        """What reaches the pumps. ``requested_m3s`` comes from the controller (auto) or the operator
        (manual); ``levels_m`` are the levels to judge trips and alarms on (NaN where unknown)."""
        self._fallbacks = self._fallbacks + 1 if solver_failed else 0
        trips, register = self._trips, self.register
        active = register.active
        if solver_failed or SOLVER_FALLBACK in active:  # off and was off: nothing to tell the register
            self._set(SOLVER_FALLBACK, solver_failed, lambda: f"QP not solved for {self._fallbacks} cycle(s)")
        trips.judge(levels_m, self._is_measured, active)  # asks _is_measured only of a tank near its trip
        self._validity.mode(mode == Mode.AUTO, mode == Mode.MANUAL)
        if forced_safe is None and mode == Mode.SAFE:
            forced_safe = "operator selected the safe state"
        held = None  # model_gain_mismatch: the flows held instead of the controller's
        if forced_safe is None and mode == Mode.AUTO:
            forced_safe, held = self._validity.hold()
        if forced_safe is None and held is None and self._fallbacks >= self.config.safety.solver_fallback_cycles:
            forced_safe = f"QP failed {self._fallbacks} cycles in a row"
        if forced_safe is None and self._tracking and None not in self.blind.bound_m:  # every tank blind
            forced_safe = "no level channel is measured"
        if forced_safe is not None or SAFE_STATE in active:
            self._set(SAFE_STATE, forced_safe is not None, forced_safe or "")
        if forced_safe is not None:
            flows, mode = self._outputs.safe(), Mode.SAFE
        elif held is not None:
            flows, mode = self._outputs.clamped(held), Mode.HOLD
        else:
            flows = self._outputs.clamped(requested_m3s)
        if trips.tripped:
            trips.stop_fed(flows)
        # No alarm on and every tank measured (most cycles): no budget to spend, no blind alarm to raise or
        # clear, nothing to sort; each call would find nothing to do.
        if self._tracking and (active or self.blind.bound_m != ALL_MEASURED):
            trips.spend_blind_budget(flows, self.blind)
        if active or trips.blind:
            trips.blind_alarms()
        return Decision((flows[0], flows[1]), mode, sorted(active) if active else [], trips.names(),
                        self.take_events() if self._pending else [])

    def _is_measured(self, i: int) -> bool:
        """Tank i's level this cycle is a trusted measurement (fed to the estimator). Before any
        track_blind (the layer used on its own), every finite level given to decide counts."""
        return self.measured_m is None or math.isfinite(self.measured_m[i])

    def trip_names(self) -> list[str]:
        """The latched trips, as the log and the status reply name them."""
        return self._trips.names()

    # -- operator -----------------------------------------------------------

    def reset_trip(self, tank: str | None, levels_m=None) -> str:
        """Reset the latched trip of ``tank`` ("T1".."T4", None = all). Returns what was done or raises
        ValueError with the reason it was refused. ``levels_m``: the levels to judge on (default: the
        last cycle's measurements; a tank that is not measured cannot be reset)."""
        if levels_m is None:
            levels_m = self.measured_m if self.measured_m is not None else self.last_levels_m
        return self._trips.reset(tank, levels_m)

    def set_alarm(self, key: str, active: bool, detail: str) -> None:
        """Alarms raised by the loop itself (driver, recorder, overrun), by the name the loop gives them."""
        if active or key in self.register.active:  # off and was off (twice a cycle): nothing to tell the register
            self._set(AlarmKey.parse(key), active, detail)

    def take_events(self) -> list[tuple[str, str]]:
        """The events raised since the last decide (by set_alarm after the outputs were written)."""
        events = self._pending
        if not events:  # most cycles: nothing happened
            return []
        taken = events[:]
        events.clear()  # the parts append to this very list
        return taken

    def acknowledge(self, alarm: str | None) -> list[DataEvent]:
        """An operator acknowledges ``alarm`` (None: all): the events of the changes, for the caller to
        log now; ValueError naming the alarm when it waits for no acknowledgement."""
        return self.register.acknowledge(alarm)
