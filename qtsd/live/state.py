"""What the live view knows of the plant: the last cycle, a bounded trend, the last events, and how fresh.

Fed by the follower's thread, read by the HTTP threads (the page's JSON and
stream, /metrics): every access holds one lock and copies out, so a reader
never sees half a cycle. Everything is bounded: the trend keeps at most
``TREND_S`` of plant time and ``TREND_POINTS`` points, the events ``EVENTS``.
"""

from __future__ import annotations

import math
import queue
import statistics
import threading
import time
from collections import deque

from qtsd.live.follow import LogFile, LogMessage
from qtsd.safety.alarms import ORDER, states_from_record
from qtsd.safety.explain import pump_story

TREND_S = 3600.0  # the longest window the page offers
TREND_POINTS = 4000
EVENTS = 30
STREAM_QUEUE = 64  # updates a page's stream may lag behind before it is dropped as too slow
STALE_INTERVALS = 3.0  # no cycle for this many usual intervals: the page says data stopped
MIN_STALE_S = 3.0


def clean(value):
    """NaN as null (JSON has no NaN): an unknown value, as the log leaves it out."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, (list, tuple)):
        return [clean(v) for v in value]
    if isinstance(value, dict):
        return {k: clean(v) for k, v in value.items()}
    return value


CYCLE_KEYS = ("t_s", "cycle", "levels_m", "estimate_m", "setpoint_m", "pump_flow_m3s", "controller_flows_m3s",
              "target_flows_m3s", "sensor_status", "mode", "alarms", "trips", "fault", "fallback", "qp_status",
              "qp_iterations", "qp_solve_s", "start_error_s", "cycle_s", "compute_s", "overrun", "skipped_deadlines",
              "unacknowledged", "model_gamma", "split_estimate", "split_half_width", "adaptation_advice",
              "model_outlets_m2", "outlet_estimate_m2", "outlet_half_width_m2")
ALARM_EVENTS = ("alarm", "alarm_cleared", "alarm_acknowledged")


def _limits(config) -> dict | None:
    if config is None:
        return None
    lim, s, m = config.limits, config.safety, config.model
    return {"period_s": config.controller.period_s, "tank_height_m": m.tank_height_m,
            "level_min_m": lim.level_min_m, "level_max_m": lim.level_max_m,
            "flow_min_m3s": lim.flow_min_m3s, "flow_max_m3s": lim.flow_max_m3s,
            "trip_level_m": list(s.trip_level_m), "high_alarm_m": list(s.high_alarm_m),
            "low_alarm_m": list(s.low_alarm_m), "gamma_a": m.gamma_a, "gamma_b": m.gamma_b,
            "adaptation": m.adaptation}


class Subscriber:
    """One page's stream: a bounded queue; a page that falls behind is dropped, never waited for."""

    def __init__(self):
        self.queue: queue.Queue = queue.Queue(STREAM_QUEUE)
        self.dropped = False

    def offer(self, item) -> None:
        try:
            self.queue.put_nowait(item)
        except queue.Full:
            self.dropped = True


class LiveState:
    """What ``qtsd live`` knows of the plant from the log: the last cycle, limits, alarms and freshness."""

    def __init__(self, control: bool = False):
        self._lock = threading.Lock()
        self.control = control
        self.file: LogFile | None = None
        self.limits: dict | None = None
        self.last: dict | None = None  # the last cycle's record (as the reader decodes it)
        self.last_received_s: float | None = None  # time.time() when it was read
        self.last_log_time_ns: int | None = None
        self._arrivals: deque[float] = deque(maxlen=11)
        self.trend: deque[dict] = deque(maxlen=TREND_POINTS)
        self.events: deque[dict] = deque(maxlen=EVENTS)
        self.stopped = False  # the last event of the run was its stop
        self.cycles = 0
        self.solver_status: dict[str, int] = {}  # cycles per qp_status since qtsd live started
        self.alarms_seen: set[str] = set()
        self.trips_seen: set[str] = set()
        # Per alarm, from its events: why it was raised and when (bounded: the alarm keys are a fixed set).
        self._alarm_facts: dict[str, dict] = {}
        # the operator froze automatic adoption (model freeze, or revert with adopt), from this run's events:
        # for a log whose records do not say it (adaptation_frozen, which the page takes where it is)
        self.adaptation_frozen = False
        self.status = "waiting for the log"
        self._subscribers: set[Subscriber] = set()

    # -- fed by the follower -----------------------------------------------------
    def on_file(self, f: LogFile) -> None:
        with self._lock:
            new_run = self.file is None or f.run != self.file.run
            self.file = f
            self.limits = _limits(f.config) or self.limits
            if new_run:
                self.trend.clear()
                self.stopped = False
                self.alarms_seen, self.trips_seen = set(), set()
                self._alarm_facts = {}
                self.adaptation_frozen = False
        self._publish("file", {"file": str(f.path), "run": f.run, "new_run": new_run, "limits": self.limits})

    def on_message(self, m: LogMessage) -> None:
        if m.topic == "/qtsd/cycle":
            self._cycle(m)
        elif m.topic == "/qtsd/event":
            e = {"t_s": m.record.get("t_s"), "kind": m.record.get("kind"), "detail": m.record.get("detail")}
            data = m.record.get("data") if isinstance(m.record.get("data"), dict) else {}
            with self._lock:
                self.events.append(e)
                self.stopped = e["kind"] == "stop"
                if e["kind"] in ALARM_EVENTS and isinstance(data.get("alarm"), str):
                    self._alarm_fact(e, data)
                if e["kind"] == "command" and data.get("command") == "model":
                    self._model_command(data.get("action"))
                stop = self._stopped_outputs(data) if self.stopped and self.last else None
            self._publish("event", {**e, **({"last": stop} if stop else {})})

    def _cycle(self, m: LogMessage) -> None:
        c = m.record
        h, r, q = c["levels_m"], c["setpoint_m"], c.get("pump_flow_m3s") or [math.nan, math.nan]
        # wall_ms: the record's wall-clock stamp (its MCAP log time), which the page's time axis is drawn in
        trend = clean({"t_s": c["t_s"], "wall_ms": m.log_time_ns // 1_000_000, "h2": h[1], "h4": h[3], "r2": r[0],
                       "r4": r[1], "qa": q[0], "qb": q[1]})
        with self._lock:
            if self.last_received_s is not None:
                self._arrivals.append(m.received_s)
            self.last, self.last_received_s, self.last_log_time_ns = c, m.received_s, m.log_time_ns
            point = self._point(c)
            self.cycles += 1
            self.stopped = False
            status = str(c.get("qp_status"))
            self.solver_status[status] = self.solver_status.get(status, 0) + 1
            self.alarms_seen.update(c.get("alarms") or ())
            self.trips_seen.update(c.get("trips") or ())
            while self.trend and self.trend[0]["t_s"] < c["t_s"] - TREND_S:
                self.trend.popleft()
            self.trend.append(trend)
        self._publish("cycle", {"cycle": point, "trend": trend, "log_time_ns": m.log_time_ns})

    def _alarm_fact(self, e: dict, data: dict) -> None:
        key, facts = data["alarm"], self._alarm_facts.setdefault(data["alarm"], {})
        if e["kind"] == "alarm":
            detail = e["detail"] or ""
            facts.update(detail=detail.removeprefix(f"{key}: "), raised_t_s=e["t_s"], cleared_t_s=None)
        elif e["kind"] == "alarm_cleared":
            facts["cleared_t_s"] = e["t_s"]

    def _model_command(self, action) -> None:
        """Automatic adoption frozen or not, as the daemon's controller has it (qtsd.control.controller):
        freeze and, with adopt, revert freeze it; resume lets it go on."""
        adopting = (self.limits or {}).get("adaptation") == "adopt"
        if action == "freeze" or (action == "revert" and adopting):
            self.adaptation_frozen = True
        elif action == "resume":
            self.adaptation_frozen = False

    def _stopped_outputs(self, data: dict) -> dict | None:
        """The daemon stopped: what its stop wrote to the pumps (its event's fields) replaces the last
        cycle's flows, so the page shows the safe state it left, not flows no pump has any more."""
        if data.get("mode") not in ("safe", "safe_unconfirmed"):
            return None  # a dry run's end, or an older log: no word of what the outputs hold
        flows = data.get("flows_m3s") if data["mode"] == "safe" else [math.nan, math.nan]
        self.last = {**self.last, "mode": data["mode"], "pump_flow_m3s": list(flows), "trips": [],
                     "stopped_by_daemon": True}
        return self._point(self.last)

    def _point(self, c: dict) -> dict:
        """The page's view of one cycle record: its fields, the alarms with their states, and why the
        pumps run as they do (qtsd.safety.explain: the same words as qtsd ctl status)."""
        point = clean({k: c.get(k) for k in CYCLE_KEYS})
        point["alarm_list"] = self._alarm_list(c)
        frozen = c.get("adaptation_frozen")  # the record's word, whichever file of the run the page began with
        point["adaptation_frozen"] = frozen if isinstance(frozen, bool) else self.adaptation_frozen
        lim = self.limits
        if lim:
            story = pump_story(c, lim["gamma_a"], lim["gamma_b"], lim["flow_min_m3s"], lim["flow_max_m3s"])
            if c.get("stopped_by_daemon"):
                story["summary"] = ("safe state, written by the daemon's stop" if c["mode"] == "safe" else
                                    "safe_unconfirmed: the daemon's stop could not write the safe state")
            point["pumps"] = clean(story)
        return point

    def _alarm_list(self, c: dict) -> list[dict]:
        """The alarms not normal, unacknowledged first (as the status lists them), from the record's
        ``alarms`` and ``unacknowledged``; a log without that field: the active alarms, state unknown."""
        states = states_from_record(c)
        if states is None:
            return [{"alarm": k, "state": "active", "detail": None, "raised_t_s": None} for k in c.get("alarms") or ()]
        rows = []
        for key, state in states.items():
            f = self._alarm_facts.get(key, {})
            rows.append({"alarm": key, "state": state, "detail": f.get("detail"), "raised_t_s": f.get("raised_t_s"),
                         "cleared_t_s": f.get("cleared_t_s") if state == "cleared_unacknowledged" else None})
        return sorted(rows, key=lambda r: (ORDER[r["state"]], -(r["raised_t_s"] or 0.0), r["alarm"]))

    def note(self, text: str) -> None:
        with self._lock:
            self.status = text

    # -- the page's stream -------------------------------------------------------
    def subscribe(self) -> Subscriber:
        s = Subscriber()
        with self._lock:
            self._subscribers.add(s)
        return s

    def unsubscribe(self, s: Subscriber) -> None:
        with self._lock:
            self._subscribers.discard(s)

    def _publish(self, kind: str, payload: dict) -> None:
        with self._lock:
            subscribers = list(self._subscribers)
        for s in subscribers:
            s.offer((kind, payload))

    # -- read by the HTTP threads ------------------------------------------------
    def freshness(self, now_s: float | None = None) -> dict:
        """How old the last cycle is, what is usual, and whether the page must say data stopped."""
        now_s = time.time() if now_s is None else now_s
        with self._lock:
            return self._freshness(now_s)

    def _freshness(self, now_s: float) -> dict:
        if self.last_received_s is None:
            return {"age_s": None, "interval_s": None, "stale": True, "stopped": self.stopped,
                    "status": self.status}
        gaps = [b - a for a, b in zip(self._arrivals, list(self._arrivals)[1:])]
        interval = statistics.median(gaps) if gaps else (self.limits or {}).get("period_s", 4.0)
        age = now_s - self.last_received_s
        return {"age_s": age, "interval_s": interval, "stopped": self.stopped, "status": self.status,
                "stale": self.stopped or age > max(STALE_INTERVALS * interval, MIN_STALE_S)}

    def snapshot(self) -> dict:
        with self._lock:
            last = self._point(self.last) if self.last else None
            return {"file": str(self.file.path) if self.file else None, "run": self.file.run if self.file else None,
                    "limits": self.limits, "last": last, "trend": list(self.trend), "events": list(self.events),
                    "control": self.control, "freshness": self._freshness(time.time())}

    def metrics_view(self) -> dict:
        with self._lock:
            return {"last": dict(self.last) if self.last else None, "received_s": self.last_received_s,
                    "solver_status": dict(self.solver_status), "cycles": self.cycles,
                    "alarms_seen": set(self.alarms_seen), "trips_seen": set(self.trips_seen),
                    "stopped": self.stopped}
