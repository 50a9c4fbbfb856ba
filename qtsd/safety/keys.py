"""The names the safety layer gives the plant's parts, and its alarms' keys, in one place.

Pure. Tanks T1..T4, level channels h1..h4 (qtsd.record's CHANNELS) (channel hn measures tank Tn), pumps A and B (ERRATA.md:
pump A feeds T1 and T4, pump B T3 and T2).

An alarm's key is an ``AlarmKey``: its kind, and for an alarm on one tank or channel, which one
(``kind:subject``, e.g. ``trip_blind:T2``). It is a str, equal to and hashed as its text, so the
register, the cycle records, the status and every caller that passes a plain name (``set_alarm``,
``ack``) see what they saw before; inside qtsd/safety the keys are made here and nowhere else.
"""

from __future__ import annotations

from qtsd.record import CHANNELS  # h1..h4, the keys of the record's per-level vectors

TANKS = ("T1", "T2", "T3", "T4")
PUMPS = ("A", "B")


class AlarmKey(str):
    """An alarm's key: ``kind`` and, for one about a tank or channel, ``subject`` (None otherwise)."""

    @classmethod
    def of(cls, kind: str, subject: str | None = None) -> "AlarmKey":
        """The key of alarm ``kind`` on ``subject`` (a tank or channel name), or of the whole plant."""
        if not kind or ":" in kind:
            raise ValueError(f"an alarm's kind is a name without ':', not {kind!r}")
        return cls(kind if subject is None else f"{kind}:{subject}")

    @classmethod
    def parse(cls, text: str) -> "AlarmKey":
        """The key a caller names as text (``trip_blind:T2``, ``cycle_overrun``)."""
        return text if isinstance(text, AlarmKey) else cls(text)

    @property
    def kind(self) -> str:
        """What the alarm is about: ``trip_blind`` of ``trip_blind:T2``."""
        return self.partition(":")[0]

    @property
    def subject(self) -> str | None:
        """The tank or channel it concerns (``T2``), None for one about the whole plant."""
        _, colon, subject = self.partition(":")
        return subject if colon else None


def _per(kind: str, names: tuple[str, ...]) -> tuple[AlarmKey, ...]:
    return tuple(AlarmKey.of(kind, n) for n in names)


SENSOR_FAILED = _per("sensor_failed", CHANNELS)  # NE43: below 3.6 or above 21 mA
SENSOR_OUT_OF_RANGE = _per("sensor_out_of_range", CHANNELS)  # NE43: 3.6-3.8 or 20.5-21 mA
SENSOR_STUCK = _per("sensor_stuck", CHANNELS)
SENSOR_IMPLAUSIBLE = _per("sensor_implausible", CHANNELS)  # a jump eq. (1) cannot explain, held back
FLOW_MISMATCH = _per("flow_mismatch", TANKS)  # a tank drifts from eq. (1): real water
HIGH = _per("high", TANKS)
LOW = _per("low", TANKS)
HIGH_HIGH = _per("high_high", TANKS)  # a latched trip (named in the record's trips, not its alarms)
BLIND = _per("blind", TANKS)  # not measured: its bound and budget
TRIP_BLIND = _per("trip_blind", TANKS)  # a blind interlock
SAFE_STATE = AlarmKey.of("safe_state")
SOLVER_FALLBACK = AlarmKey.of("solver_fallback")
MODEL_GAIN_MISMATCH = AlarmKey.of("model_gain_mismatch")
