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
              "qp_iterations", "qp_solve_s", "start_error_s", "cycle_s", "compute_s", "overrun", "skipped_deadlines")


def _limits(config) -> dict | None:
    if config is None:
        return None
    lim, s, m = config.limits, config.safety, config.model
    return {"period_s": config.controller.period_s, "tank_height_m": m.tank_height_m,
            "level_min_m": lim.level_min_m, "level_max_m": lim.level_max_m,
            "flow_min_m3s": lim.flow_min_m3s, "flow_max_m3s": lim.flow_max_m3s,
            "trip_level_m": list(s.trip_level_m), "high_alarm_m": list(s.high_alarm_m),
            "low_alarm_m": list(s.low_alarm_m), "gamma_a": m.gamma_a, "gamma_b": m.gamma_b}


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
        self._publish("file", {"file": str(f.path), "run": f.run, "new_run": new_run, "limits": self.limits})

    def on_message(self, m: LogMessage) -> None:
        if m.topic == "/qtsd/cycle":
            self._cycle(m)
        elif m.topic == "/qtsd/event":
            e = {"t_s": m.record.get("t_s"), "kind": m.record.get("kind"), "detail": m.record.get("detail")}
            with self._lock:
                self.events.append(e)
                self.stopped = e["kind"] == "stop"
            self._publish("event", e)

    def _cycle(self, m: LogMessage) -> None:
        c = m.record
        point = clean({k: c.get(k) for k in CYCLE_KEYS})
        h, r, q = c["levels_m"], c["setpoint_m"], c.get("pump_flow_m3s") or [math.nan, math.nan]
        trend = clean({"t_s": c["t_s"], "h2": h[1], "h4": h[3], "r2": r[0], "r4": r[1], "qa": q[0], "qb": q[1]})
        with self._lock:
            if self.last_received_s is not None:
                self._arrivals.append(m.received_s)
            self.last, self.last_received_s, self.last_log_time_ns = c, m.received_s, m.log_time_ns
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
            last = clean({k: self.last.get(k) for k in CYCLE_KEYS}) if self.last else None
            return {"file": str(self.file.path) if self.file else None, "run": self.file.run if self.file else None,
                    "limits": self.limits, "last": last, "trend": list(self.trend), "events": list(self.events),
                    "control": self.control, "freshness": self._freshness(time.time())}

    def metrics_view(self) -> dict:
        with self._lock:
            return {"last": dict(self.last) if self.last else None, "received_s": self.last_received_s,
                    "solver_status": dict(self.solver_status), "cycles": self.cycles,
                    "alarms_seen": set(self.alarms_seen), "trips_seen": set(self.trips_seen),
                    "stopped": self.stopped}
