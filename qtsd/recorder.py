"""MCAP flight recorder: JSON messages, one JSON Schema per channel, zstd chunks.

Log times are nanoseconds since the Unix epoch (Foxglove's convention): the
wall-clock time at the start of the run plus the run's own time ``t_s``, so
a dry run on a virtual clock lays out like a real one.
"""

from __future__ import annotations

import fcntl
import json
import math
import os
from pathlib import Path

import orjson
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
        "estimator_levels_m": _number_array(4, nullable=True),  # null: not trusted by the safety layer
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
        # the flows the controller was told the pumps got in the period before (null: unknown)
        "previous_flows_m3s": {"oneOf": [{"type": "null"}, _number_array(2, nullable=True)]},
        "output_v": _number_array(2),
        "mode": {"type": "string", "enum": ["auto", "manual", "safe"]},
        "fault": STR_OR_NULL,
        "fallback": STR_OR_NULL,
        "compute_s": NUM,
        # The safety layer's view (every run): active alarms and latched trips, and whether
        # the estimator was reinitialised after this cycle (a replay resets there too).
        "alarms": {"type": "array", "items": {"type": "string"}},
        "trips": {"type": "array", "items": {"type": "string"}},
        "controller_reset": {"type": "boolean"},
        # Written by the daemon (not by a dry run): the cycle's timing.
        "cycle": {"type": "integer"},  # k: the cycle's start deadline is t0 + k * period
        "start_error_s": NUM,  # how late (+) or early (-) the cycle started against its schedule
        "cycle_s": NUM,  # wall time of the whole cycle
        "overrun": {"type": "boolean"},
        "read_s": NUM,  # driver time of the read
        "write_s": NUM,  # driver time of the write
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
NULLABLE = ("raw_v", "currents_a", "levels_m", "estimator_levels_m", "pump_flow_m3s", "previous_flows_m3s")
_NULLABLE_SET = frozenset(NULLABLE)

# The summary written at close holds a chunk index per chunk: 85 B + 10 B per channel in it.
INDEX_BYTES_PER_CHUNK = 128
RUN_METADATA = "qtsd"  # version, controller, config, scenario: the same in every file of a run
FILE_METADATA = "qtsd.file"  # which run a file belongs to, and its place in it
REPAIR_METADATA = "qtsd.repair"  # in a file closed after the fact: what was lost (kind, why, after_ns)


def _require_finite(message: dict) -> None:
    """ValueError for a NaN or infinity outside the nullable fields: JSON has no such number.

    (orjson would write it as null, which the channel's schema does not allow there; the
    rotating recorder drops such a message with a recording_error event instead.)
    """
    for key, value in message.items():
        if key in _NULLABLE_SET:
            continue
        if type(value) is float:
            if not math.isfinite(value):
                raise ValueError(f"{key} = {value} is not a JSON number")
        elif type(value) is list and value:
            rows = value if type(value[0]) is list else (value,)
            for row in rows:
                try:
                    total = math.fsum(row)  # NaN or inf anywhere makes the sum so: one C call a row
                except TypeError:
                    break  # strings (status, alarms): nothing to check
                if not math.isfinite(total):
                    raise ValueError(f"{key} = {value} holds a number JSON cannot hold")


def _without_nan(message: dict) -> dict:
    """The message with NaN as null in the nullable fields; a copy only when there is a NaN."""
    for key in NULLABLE:
        values = message.get(key)
        if values is not None and any(v != v for v in values):
            message = {**message, key: [v if v == v else None for v in values]}
    return message


class Recorder:
    """One MCAP log file.

    ``write`` adds a message to the chunk being built in memory; ``commit``
    closes that chunk, writes it and flushes the file, so that what was
    written so far survives a SIGKILL of the process (the kernel keeps the
    page cache). With ``fsync`` it also survives a power cut, at the cost of
    a disk write per commit. Between commits a chunk is also closed when it
    passes ``chunk_size_bytes``. A killed file has no footer and no summary:
    qtsd.logs reads it to its last complete chunk.

    Errors of the file (OSError) are raised to the caller; RotatingRecorder
    is the one that turns them into a fault instead.
    """

    def __init__(self, path: str | Path, start_epoch_ns: int, metadata: dict[str, str], *,
                 fsync: bool = False, file_metadata: dict[str, str] | None = None,
                 chunk_size_bytes: int = 1024 * 1024):
        self.path = Path(path)
        self._fsync = fsync
        self._file = open(self.path, "wb")
        try:
            # held until close: `qtsd repair` and the next run's repair leave a file being written alone
            fcntl.flock(self._file, fcntl.LOCK_EX | fcntl.LOCK_NB)
            self._writer = Writer(self._file, compression=CompressionType.ZSTD, chunk_size=chunk_size_bytes)
            self._writer.start(profile="", library=f"qtsd {__version__}")
            self._start_ns = start_epoch_ns
            self._channels: dict[str, int] = {}
            self._sequence = 0
            self._chunks = 0
            for topic, schema in TOPICS.items():
                sid = self._writer.register_schema(
                    name=schema["title"], encoding="jsonschema", data=json.dumps(schema).encode()
                )
                self._channels[topic] = self._writer.register_channel(topic=topic, message_encoding="json",
                                                                      schema_id=sid)
            self._writer.add_metadata(RUN_METADATA, metadata)
            if file_metadata:
                self._writer.add_metadata(FILE_METADATA, file_metadata)
        except BaseException:
            self._file.close()
            raise

    def write(self, topic: str, t_s: float, message: dict) -> None:
        stamp = self._start_ns + int(round(t_s * 1e9))
        message = _without_nan(message)
        _require_finite(message)
        data = orjson.dumps(message, option=orjson.OPT_SERIALIZE_NUMPY)
        self._sequence += 1
        self._writer.add_message(self._channels[topic], log_time=stamp, data=data, publish_time=stamp,
                                 sequence=self._sequence)

    def event(self, t_s: float, kind: str, detail: str) -> None:
        self.write("/qtsd/event", t_s, {"t_s": t_s, "kind": kind, "detail": detail})

    def commit(self) -> None:
        """The cycle is complete: make everything written so far readable after a SIGKILL."""
        self._writer.flush()  # closes the open chunk (one zstd frame) and flushes the file object
        self._chunks += 1
        if self._fsync:
            os.fsync(self._file.fileno())

    def unlinked(self) -> bool:
        """The file is no longer reachable by its path (deleted, or its directory removed or moved):
        what is written to it now is lost the moment it is closed."""
        st = os.fstat(self._file.fileno())
        if st.st_nlink == 0:
            return True
        try:
            return os.stat(self.path).st_ino != st.st_ino
        except OSError:
            return True

    @property
    def size_bytes(self) -> int:
        """What the file will hold once closed: its bytes so far plus the index that close() adds."""
        return self._file.tell() + INDEX_BYTES_PER_CHUNK * self._chunks


    def close(self) -> None:
        if self._file.closed:
            return
        try:
            self._writer.finish()
            self._file.flush()
            if self._fsync:
                os.fsync(self._file.fileno())
        finally:
            self._file.close()

    def abandon(self) -> None:
        """Close the file after a write error, without the footer; what was committed stays readable."""
        try:
            self._file.close()
        except OSError:
            pass  # the buffered tail that failed to write fails again: it is lost either way

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
