"""MCAP flight recorder: JSON messages, one JSON Schema per channel, zstd chunks.

Log times are nanoseconds since the Unix epoch (Foxglove's convention): the
wall-clock time at the start of the run plus the run's own time ``t_s``, so
a dry run on a virtual clock lays out like a real one.
"""

from __future__ import annotations

import json
from pathlib import Path

from mcap.writer import CompressionType, Writer

from . import __version__


def _number_array(n: int | None = None, nullable: bool = False) -> dict:
    item = {"type": ["number", "null"]} if nullable else {"type": "number"}
    schema = {"type": "array", "items": item}
    if n is not None:
        schema.update(minItems=n, maxItems=n)
    return schema


NUM = {"type": "number"}
STR_OR_NULL = {"type": ["string", "null"]}

CYCLE_SCHEMA = {
    "title": "qtsd.Cycle",
    "description": "One control cycle: what the controller saw, thought and did. Levels in m, flows in m^3/s.",
    "type": "object",
    "properties": {
        "t_s": NUM,
        "raw_v": _number_array(4, nullable=True),
        "currents_a": _number_array(4, nullable=True),
        "sensor_status": {"type": "array", "items": {"type": "string"}, "minItems": 4, "maxItems": 4},
        "levels_m": _number_array(4, nullable=True),
        "setpoint_m": _number_array(2),
        "estimate_m": _number_array(4),
        "disturbance_m": _number_array(4),
        "target_levels_m": _number_array(4),
        "target_flows_m3s": _number_array(2),
        "target_clipped": {"type": "boolean"},
        "qp_status": {"type": "string"},
        "qp_iterations": {"type": "integer"},
        "qp_solve_s": NUM,
        "planned_flows_m3s": {"type": "array", "items": _number_array(2)},
        "controller_flows_m3s": _number_array(2),
        "pump_flow_m3s": _number_array(2, nullable=True),  # null: the write failed
        "output_v": _number_array(2),
        "mode": {"type": "string", "enum": ["auto", "manual", "safe"]},
        "fault": STR_OR_NULL,
        "fallback": STR_OR_NULL,
        "compute_s": NUM,
    },
    "required": ["t_s", "levels_m", "setpoint_m", "pump_flow_m3s", "mode", "qp_status", "compute_s"],
    "additionalProperties": False,
}

PLANT_SCHEMA = {
    "title": "qtsd.SimPlant",
    "description": "True state of the simulated plant (not seen by the controller).",
    "type": "object",
    "properties": {"t_s": NUM, "levels_m": _number_array(4), "flow_m3s": _number_array(2)},
    "required": ["t_s", "levels_m", "flow_m3s"],
    "additionalProperties": False,
}

EVENT_SCHEMA = {
    "title": "qtsd.Event",
    "type": "object",
    "properties": {"t_s": NUM, "kind": {"type": "string"}, "detail": {"type": "string"}},
    "required": ["t_s", "kind", "detail"],
    "additionalProperties": False,
}

TOPICS = {"/qtsd/cycle": CYCLE_SCHEMA, "/qtsd/sim/plant": PLANT_SCHEMA, "/qtsd/event": EVENT_SCHEMA}


# Fields that may hold NaN (a failed channel, a failed write). JSON has no
# NaN: they are written as null. Only these are scanned, to keep recording cheap.
NULLABLE = ("raw_v", "currents_a", "levels_m", "pump_flow_m3s")


def _nulls_for_nan(values):
    return [v if v == v else None for v in values]


class Recorder:
    def __init__(self, path: str | Path, start_epoch_ns: int, metadata: dict[str, str]):
        self._file = open(path, "wb")
        self._writer = Writer(self._file, compression=CompressionType.ZSTD)
        self._writer.start(profile="", library=f"qtsd {__version__}")
        self._start_ns = start_epoch_ns
        self._channels: dict[str, int] = {}
        self._sequence = 0
        for topic, schema in TOPICS.items():
            sid = self._writer.register_schema(
                name=schema["title"], encoding="jsonschema", data=json.dumps(schema).encode()
            )
            self._channels[topic] = self._writer.register_channel(topic=topic, message_encoding="json", schema_id=sid)
        self._writer.add_metadata("qtsd", metadata)

    def write(self, topic: str, t_s: float, message: dict) -> None:
        stamp = self._start_ns + int(round(t_s * 1e9))
        for key in NULLABLE:
            if key in message:
                message[key] = _nulls_for_nan(message[key])
        data = json.dumps(message, allow_nan=False).encode()
        self._sequence += 1
        self._writer.add_message(self._channels[topic], log_time=stamp, data=data, publish_time=stamp,
                                 sequence=self._sequence)

    def event(self, t_s: float, kind: str, detail: str) -> None:
        self.write("/qtsd/event", t_s, {"t_s": t_s, "kind": kind, "detail": detail})

    def close(self) -> None:
        if self._file.closed:
            return
        self._writer.finish()
        self._file.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
