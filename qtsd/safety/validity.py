"""Model validity in the loop: the gain check (qtsd.safety.gain), its latch, and its graded response.

Pure: no I/O, no clock. On the trusted levels only, and only in auto: the identification experiments
of manual mode shut outlets and take walls out. The window restarts on anything that breaks the
balance (a late cycle, a tank that drifts from the physics: ``flow_mismatch``). A contradiction
latches ``model_gain_mismatch``; in auto the pumps then hold the flows of the last measured steady
state (qtsd.safety.hold). Manual mode clears the latch: the check starts afresh.
"""

from __future__ import annotations

from qtsd.plant.physics import TankParameters
from qtsd.safety.gain import GainSignCheck
from qtsd.safety.hold import GainMismatchResponse
from qtsd.safety.keys import MODEL_GAIN_MISMATCH
from qtsd.safety.plausible import SetAlarm

ALARM = MODEL_GAIN_MISMATCH


class ModelValidity:
    """The gain check's verdict, latched, and what the pumps get while it stands."""

    def __init__(self, tanks: TankParameters, period_s: float, level_min_m: float, level_max_m: float,
                 set_alarm: SetAlarm, active: dict):
        self.check = GainSignCheck(tanks, period_s)
        self.response = GainMismatchResponse(level_min_m, level_max_m)
        self.mismatch: str | None = None  # latched: why the model's gain sign is contradicted
        self.trusted_m: list[float] | None = None  # this cycle's trusted levels (NaN: not), what the hold is judged on
        self.auto = True  # the last decide was in auto: only then is the rig as the model has it
        self._set, self._active = set_alarm, active  # the alarm register's setter and its active alarms

    def add(self, t_s: float, levels_m, flows_m3s, balance_broken: bool) -> None:
        """One cycle's trusted levels (NaN: not trusted) and the applied flows (None: unknown).
        ``balance_broken``: a tank drifts from the physics, or there were no levels to check against."""
        self.trusted_m = levels_m
        self.response.steady.add(t_s, levels_m, flows_m3s, self.auto)
        check = self.check
        if not self.auto or balance_broken:  # also a leak, a valve, a late cycle
            check.restart()
            if not self.auto:
                return
        if check.add(t_s, levels_m, flows_m3s) and self.mismatch is None:
            self.mismatch = self._why(flows_m3s)
        if self.mismatch is not None or ALARM in self._active:  # off and was off: nothing to tell the register
            self._set(ALARM, self.mismatch is not None, lambda: self.mismatch)

    def _why(self, flows_m3s) -> str:
        """The contradiction came: begin the hold, and say what was measured and what the pumps get."""
        gamma_a, gamma_b, det, _ = self.check.last or (0.0, 0.0, 0.0, 0.0)
        response = self.response
        response.begin(flows_m3s)
        held = response.held_m3s
        action = (f"in auto the pumps hold {held[0] * 1e6:.2f} / {held[1] * 1e6:.2f} ml/s, {response.source}, "
                  f"and get the safe flows only if a level leaves the limits" if held is not None else
                  f"in auto the pumps get the safe flows ({response.source})")
        return (f"over the last {self.check.window} cycles the measured levels and flows give the split "
                f"gamma_a {gamma_a:.2f}, gamma_b {gamma_b:.2f}: 1 - gamma_a - gamma_b = {det:+.2f}, the model's is "
                f"{self.check.model_det:+.2f}. The controller would drive the pumps the wrong way: {action}. "
                f"Identify gamma (qtsd ctl experiment steady-states, qtsd identify) and restart")

    def mode(self, auto: bool, manual: bool) -> None:
        """The mode this cycle decides in. Manual: the operator took the pumps; judge afresh when auto
        returns."""
        self.auto = auto
        if manual and self.mismatch is not None:
            self.mismatch = None
            self.check.restart()
            self.response.clear()
            self._set(ALARM, False, "")

    def hold(self) -> tuple[str | None, tuple[float, float] | None]:
        """In auto with the latch on: (why the safe flows, None) once a trusted level left the limits,
        else (None, the flows to hold). (None, None) when the latch is off."""
        if self.mismatch is None:
            return None, None
        return self.response.decide(self.trusted_m)
