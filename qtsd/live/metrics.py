"""/metrics: the plant's last cycle for Prometheus, in its text format (prometheus_client).

Names follow Prometheus' naming rules (prometheus.io/docs/practices/naming):
a ``qtsd_`` prefix, base units in the name in plural (``_meters``,
``_seconds``, ``_cubic_meters_per_second``), ``_total`` on counters, one
label per dimension (tank, pump, mode, alarm). A value that is unknown in the
log (a failed sensor) has no sample: Prometheus has no "unknown", and a 0
would be a level.
"""

from __future__ import annotations

import math
import time

from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily
from prometheus_client.exposition import generate_latest
from prometheus_client.registry import CollectorRegistry

from qtsd.live.state import LiveState
from qtsd.mode import Mode
from qtsd.safety.keys import PUMPS, TANKS  # the plant's names: T1..T4, pumps A and B

SETPOINT_TANKS = (TANKS[1], TANKS[3])  # h2 and h4 are controlled


def _split(name: str) -> tuple[str, str]:
    """An alarm or trip name ``kind:target`` (``low:T3``, ``sensor_failed:h2``) as its two labels."""
    kind, _, target = name.partition(":")
    return kind, target


class _PlantCollector:
    def __init__(self, state: LiveState):
        self.state = state

    def collect(self):
        v = self.state.metrics_view()
        c = v["last"]
        age = GaugeMetricFamily("qtsd_last_cycle_age_seconds",
                                "Wall time since qtsd live read the last cycle (NaN: none read yet)")
        age.add_metric([], math.nan if v["received_s"] is None else time.time() - v["received_s"])
        yield age
        stopped = GaugeMetricFamily("qtsd_daemon_stopped", "1 when the run's last event is its stop")
        stopped.add_metric([], 1.0 if v["stopped"] else 0.0)
        yield stopped
        cycles = CounterMetricFamily("qtsd_cycles", "Cycles qtsd live has read since it started")
        cycles.add_metric([], v["cycles"])
        yield cycles
        solver = CounterMetricFamily("qtsd_solver_status_cycles", "Cycles per solver status (qp_status)",
                                     labels=["status"])
        for status, n in sorted(v["solver_status"].items()):
            solver.add_metric([status], n)
        yield solver
        if c is None:
            return
        yield from self._per("qtsd_level_meters", "Measured level per tank", "tank", TANKS, c.get("levels_m"))
        yield from self._per("qtsd_estimate_meters", "Observer's level estimate per tank", "tank", TANKS,
                             c.get("estimate_m"))
        yield from self._per("qtsd_setpoint_meters", "Setpoint of h2 and h4", "tank", SETPOINT_TANKS,
                             c.get("setpoint_m"))
        yield from self._per("qtsd_pump_flow_cubic_meters_per_second", "Flow commanded to each pump", "pump",
                             PUMPS, c.get("pump_flow_m3s"))
        mode = GaugeMetricFamily("qtsd_mode", "1 for the mode that decided the outputs", labels=["mode"])
        for m in Mode:
            mode.add_metric([str(m)], 1.0 if c.get("mode") == str(m) else 0.0)
        yield mode
        yield self._flags("qtsd_alarm", "1 while the alarm stands, 0 once cleared", "alarm",
                          set(c.get("alarms") or ()), v["alarms_seen"])
        waiting = set(c.get("unacknowledged") or ())  # ISA-18.2: active or cleared, not yet acknowledged
        yield self._flags("qtsd_alarm_unacknowledged", "1 while the alarm waits for an operator's acknowledgement "
                          "(its cause may have cleared), 0 once acknowledged", "alarm", waiting,
                          v["alarms_seen"] | waiting)
        yield self._flags("qtsd_trip", "1 while the trip is latched, 0 once reset", "trip",
                          set(c.get("trips") or ()), v["trips_seen"])
        for name, key, what in (("qtsd_cycle_start_error_seconds", "start_error_s", "How late the last cycle started"),
                                ("qtsd_cycle_duration_seconds", "cycle_s", "Wall time of the last cycle"),
                                ("qtsd_qp_solve_seconds", "qp_solve_s", "PIQP's time in the last cycle")):
            if isinstance(c.get(key), (int, float)):
                g = GaugeMetricFamily(name, what)
                g.add_metric([], float(c[key]))
                yield g
        t = GaugeMetricFamily("qtsd_run_time_seconds", "t_s of the last cycle: plant time since the run started")
        t.add_metric([], float(c["t_s"]))
        yield t

    @staticmethod
    def _per(name, what, label, keys, values):
        g = GaugeMetricFamily(name, what, labels=[label])
        for k, x in zip(keys, values or ()):
            if isinstance(x, (int, float)) and math.isfinite(x):
                g.add_metric([k], float(x))
        yield g

    @staticmethod
    def _flags(name, what, label, active: set[str], seen: set[str]):
        g = GaugeMetricFamily(name, what, labels=[label, "kind", "target"])
        for a in sorted(seen | active):
            g.add_metric([a, *_split(a)], 1.0 if a in active else 0.0)
        return g


def make_registry(state: LiveState) -> CollectorRegistry:
    registry = CollectorRegistry(auto_describe=False)
    registry.register(_PlantCollector(state))
    return registry


def render(registry: CollectorRegistry) -> bytes:
    return generate_latest(registry)
