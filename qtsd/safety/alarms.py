"""The alarm register: each alarm's ISA-18.2 state, and the events its changes make.

Pure: no I/O and no clock; the layer tells it the cycle's time (``now_s``).

The states are A to D of the alarm state transition diagram of ANSI/ISA-18.2-2016
(IEC 62682:2014), the four an alarm without shelving, suppression or a latch has
(the same letters as Beckhoff's E_MTP_AlarmState for the MTP/NAMUR module type
package; the event sequence of OPC UA Part 9, Annex B.1, "single state example"):

- A normal: the condition is false and nothing waits for the operator;
- B active, unacknowledged: the condition became true (from A, or again from D);
- C active, acknowledged: an operator acknowledged B;
- D cleared, unacknowledged (ISA's "returned to normal, unacknowledged"): B whose
  condition went false before anyone acknowledged it.

Transitions: A -> B the condition becomes true; B -> C acknowledged; B -> D the
condition goes false; C -> A the condition goes false; D -> A acknowledged; D -> B
the condition comes back before the acknowledgement (a re-alarm: the operator has
not seen it yet, so it is new to them). An acknowledgement of C or A changes nothing.
So an alarm that told nobody stays on the list until someone has seen it, and one
that was seen goes away with its cause.

Every change is an event (kind, detail, data): ``alarm`` (-> B), ``alarm_cleared``
(B -> D, C -> A) and ``alarm_acknowledged`` (B -> C, D -> A), each with the alarm's
key and its new state as fields (qtsd.runtime.events).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

NORMAL = "normal"
ACTIVE_UNACKNOWLEDGED = "active_unacknowledged"
ACTIVE_ACKNOWLEDGED = "active_acknowledged"
CLEARED_UNACKNOWLEDGED = "cleared_unacknowledged"
STATES = (NORMAL, ACTIVE_UNACKNOWLEDGED, ACTIVE_ACKNOWLEDGED, CLEARED_UNACKNOWLEDGED)
# How the status and the page list the alarms: what waits for the operator first, the newest cause on top.
ORDER = {ACTIVE_UNACKNOWLEDGED: 0, CLEARED_UNACKNOWLEDGED: 1, ACTIVE_ACKNOWLEDGED: 2}


class DataEvent(tuple):
    """An event (kind, detail) that also carries its facts as fields (``data``, qtsd.runtime.events).

    Still the pair the cycle's events are everywhere else (``kind, detail = event``, and equal to
    ``(kind, detail)``), so code that reads events as pairs reads these too."""

    data: dict

    def __new__(cls, kind: str, detail: str, data: dict):
        self = super().__new__(cls, (kind, detail))
        self.data = data
        return self


@dataclass
class Alarm:
    """One alarm that is not normal: its ISA-18.2 state, why, and when it came and went."""

    state: str
    detail: str  # why, as it last stood while active (kept after the condition clears: what happened)
    raised_t_s: float  # when it last went to B
    cleared_t_s: float | None = None  # when its condition last went false


class AlarmRegister:
    """Every alarm's ISA-18.2 state (the module's A-D), and an event for each change."""

    def __init__(self, on_change: Callable[[DataEvent], None]):
        self.alarms: dict[str, Alarm] = {}  # every alarm not in A (normal)
        self.active: dict[str, str] = {}  # the alarms whose condition is true -> why (states B and C)
        self.now_s = 0.0  # the cycle's time, as the layer was told it
        self.on_change = on_change  # each change of a condition's state, as it happens

    def state(self, key: str) -> str:
        """The state of alarm ``key``: normal when the register does not hold it."""
        a = self.alarms.get(key)
        return a.state if a else NORMAL

    def unacknowledged(self) -> list[str]:
        """The alarms that wait for the operator (B and D), sorted: the cycle record's field."""
        if not self.alarms:
            return []
        return sorted(k for k, a in self.alarms.items() if a.state in (ACTIVE_UNACKNOWLEDGED, CLEARED_UNACKNOWLEDGED))

    def set(self, key: str, active: bool, detail) -> None:
        """The condition of ``key`` this cycle. ``detail``: a string, or a function giving one
        (formatted only when the alarm is on: most alarms are off in most cycles)."""
        if not active:
            if key in self.active:
                del self.active[key]
                a = self.alarms[key]
                a.cleared_t_s = self.now_s
                if a.state == ACTIVE_ACKNOWLEDGED:
                    del self.alarms[key]
                    self.on_change(_event("alarm_cleared", key, NORMAL, key))
                else:
                    a.state = CLEARED_UNACKNOWLEDGED
                    self.on_change(_event("alarm_cleared", key, CLEARED_UNACKNOWLEDGED, key))
            return
        if callable(detail):
            detail = detail()
        self.active[key] = detail
        known = self.alarms.get(key)
        if known is None or known.state == CLEARED_UNACKNOWLEDGED:
            self.alarms[key] = Alarm(ACTIVE_UNACKNOWLEDGED, detail, self.now_s)
            self.on_change(_event("alarm", key, ACTIVE_UNACKNOWLEDGED, f"{key}: {detail}"))
        else:
            known.detail = detail

    def acknowledge(self, key: str | None) -> list[DataEvent]:
        """Acknowledge ``key`` (None: every unacknowledged alarm). Returns the events of the
        changes, for the caller to log at its time (an operator's command comes between cycles);
        ValueError naming the alarm when it is not one that waits for an acknowledgement."""
        if key is None:
            keys = self.unacknowledged()
        else:
            state = self.state(key)
            if state not in (ACTIVE_UNACKNOWLEDGED, CLEARED_UNACKNOWLEDGED):
                waiting = ", ".join(self.unacknowledged()) or "none"
                why = "is already acknowledged" if state == ACTIVE_ACKNOWLEDGED else "is not an alarm on the list"
                raise ValueError(f"ack: {key!r} {why}; unacknowledged alarms: {waiting}")
            keys = [key]
        done = []
        for k in keys:
            a = self.alarms[k]
            if a.state == ACTIVE_UNACKNOWLEDGED:
                a.state = ACTIVE_ACKNOWLEDGED
                done.append(_event("alarm_acknowledged", k, ACTIVE_ACKNOWLEDGED, f"{k}: acknowledged, still active"))
            else:
                del self.alarms[k]
                done.append(_event("alarm_acknowledged", k, NORMAL, f"{k}: acknowledged, its cause had cleared"))
        return done

    def listed(self) -> list[dict]:
        """Every alarm not normal, as the status and the page list them: unacknowledged first (active,
        then cleared), then the acknowledged active ones; the latest raised first within each."""
        rows = [{"alarm": k, "state": a.state, "detail": a.detail, "raised_t_s": a.raised_t_s,
                 "cleared_t_s": a.cleared_t_s if a.state == CLEARED_UNACKNOWLEDGED else None}
                for k, a in self.alarms.items()]
        return sorted(rows, key=lambda r: (ORDER[r["state"]], -r["raised_t_s"], r["alarm"]))


def _event(kind: str, key: str, state: str, detail: str) -> DataEvent:
    return DataEvent(kind, detail, {"alarm": key, "alarm_state": state})


def states_from_record(record: dict) -> dict[str, str] | None:
    """Each alarm's state from one cycle record (its ``alarms``, active, and ``unacknowledged``):
    the alarms not normal. None: a log from before the field (qtsd 0.1.0), whose states are unknown."""
    waiting = record.get("unacknowledged")
    if waiting is None:
        return None
    active = set(record.get("alarms") or ())
    out = {k: ACTIVE_UNACKNOWLEDGED if k in active else CLEARED_UNACKNOWLEDGED for k in waiting}
    out.update({k: ACTIVE_ACKNOWLEDGED for k in active if k not in out})
    return out
