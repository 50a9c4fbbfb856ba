"""MCAP flight recorder: JSON messages, one JSON Schema per channel, zstd chunks.

Log times are nanoseconds since the Unix epoch (Foxglove's convention): the
wall-clock time at the start of the run plus the run's own time ``t_s``, so
a dry run on a virtual clock lays out like a real one.
"""

from __future__ import annotations

import errno
import fcntl
import json
import math
import os
from math import fsum
import stat
import time
from pathlib import Path

import orjson

from qtsd import __version__
from qtsd.record import CHANNELS, CYCLE_FIELDS, CYCLE_REQUIRED, NUM, PUMP_KEYS, SETPOINT, STR  # noqa: F401 (re-exported)
from qtsd.record import Field, keyed as _keyed
from qtsd.recording.compiled_encoder import NOT_TAKEN, TO_INTEGER, CompiledEncoders, limit, scale
from qtsd.recording.mcap_writer import McapWriter
from qtsd.runtime.events import DATA_SCHEMA, to_logged


# The message form (LOG_FORMAT, in the run's metadata). Form 2 uses only what the JSON Schema
# parser of Foxglove and Lichtblick accepts (packages/mcap-support/src/parseJsonSchema.ts):
# one `type` per field, never a list of types, no null, no arrays of arrays, no oneOf. So a
# vector is an object with one number per tank or pump, and an unknown value (NaN in memory:
# a failed sensor, a failed write) is a key left out: a plot has no point there, not a 0.
# A None in memory (no fault, no fallback) is a field left out. qtsd 0.1.0 wrote form 1
# (no log_format key): arrays holding null. qtsd.recording.reader reads both back to the same records.
LOG_FORMAT_KEY = "log_format"
LOG_FORMAT = "2"

# Per channel, the vector fields: the in-memory list's order is the order of the keys.
VECTORS: dict[str, dict[str, tuple[str, ...]]] = {
    "/qtsd/cycle": {f.name: f.vector for f in CYCLE_FIELDS if f.vector},
    "/qtsd/sim/plant": {"levels_m": CHANNELS, "flow_m3s": PUMP_KEYS},
    "/qtsd/cycle/detail": {f.name: f.vector for f in CYCLE_FIELDS if f.vector and f.detail},
}
# Per channel, the fields that are a list of vectors (the plan: one row per step of the horizon).
# (A cycle's detail fields are on their own channel since form 2's recorder.detail; older logs have them in the cycle.)
ROWS: dict[str, dict[str, tuple[str, ...]]] = {"/qtsd/cycle": {f.name: f.rows for f in CYCLE_FIELDS if f.rows},
                                               "/qtsd/cycle/detail": {f.name: f.rows for f in CYCLE_FIELDS
                                                                      if f.rows and f.detail}}
# Fields that are None in memory when there is nothing to say: left out of the message.
OPTIONAL_NONE = ("fault", "fallback")

# Built from qtsd.record.CYCLE_FIELDS: a field of the record is one row there. The detail fields
# (Field.detail) have their own channel, written only with recorder.detail = true: what a viewer
# plots every day stays small, and the cycle's t_s joins the two.
CYCLE_SCHEMA = {
    "title": "qtsd.Cycle",
    "description": "One control cycle: what the controller saw, thought and did. Levels in m, flows in m^3/s. "
                   "A key left out of a per-tank or per-pump object is unknown (a failed sensor, a failed write).",
    "type": "object",
    "properties": {f.name: f.schema for f in CYCLE_FIELDS if not f.detail},
    "required": list(CYCLE_REQUIRED),
    "additionalProperties": False,
}
DETAIL_TOPIC = "/qtsd/cycle/detail"
DETAIL_SCHEMA = {
    "title": "qtsd.CycleDetail",
    "description": "The cycle's details (recorder.detail = true): the fields of /qtsd/cycle at the same t_s "
                   "that a day's log leaves out, such as the whole plan.",
    "type": "object",
    "properties": {"t_s": NUM, **{f.name: f.schema for f in CYCLE_FIELDS if f.detail}},
    "required": ["t_s"],
    "additionalProperties": False,
}

PLANT_FIELDS = (Field("t_s", NUM), Field("levels_m", _keyed(CHANNELS, "true levels"), vector=CHANNELS),
                Field("flow_m3s", _keyed(PUMP_KEYS, "true flows"), vector=PUMP_KEYS))
PLANT_SCHEMA = {
    "title": "qtsd.SimPlant",
    "description": "True state of the simulated plant (not seen by the controller).",
    "type": "object",
    "properties": {f.name: f.schema for f in PLANT_FIELDS},
    "required": ["t_s", "levels_m", "flow_m3s"],
    "additionalProperties": False,
}

EVENT_SCHEMA = {
    "title": "qtsd.Event",
    "description": "Something that happened: detail is a sentence for a person; data, where the kind has "
                   "facts to give, holds them as fields (qtsd.runtime.events).",
    "type": "object",
    "properties": {"t_s": NUM, "kind": STR, "detail": STR, "data": DATA_SCHEMA},
    "required": ["t_s", "kind", "detail"],
    "additionalProperties": False,
}

# In the order a file declares them (the reader relies on it where a file lost its declarations);
# the detail channel, last, only in a file written with recorder.detail = true.
TOPICS = {"/qtsd/cycle": CYCLE_SCHEMA, "/qtsd/sim/plant": PLANT_SCHEMA, "/qtsd/event": EVENT_SCHEMA,
          DETAIL_TOPIC: DETAIL_SCHEMA}
_REQUIRED = {topic: frozenset(schema["required"]) for topic, schema in TOPICS.items()}

# The summary written at close holds a chunk index per chunk: 85 B + 10 B per channel in it.
INDEX_BYTES_PER_CHUNK = 128
# and again each schema and channel (the MCAP spec's summary section): its data and a record's fields,
# name and topic (at most ~70 B, the longest name is 29 characters)
SUMMARY_BYTES_PER_TOPIC = 128
RUN_METADATA = "qtsd"  # version, controller, config, scenario, log_format: the same in every file of a run
FILE_METADATA = "qtsd.file"  # which run a file belongs to, and its place in it
REPAIR_METADATA = "qtsd.repair"  # in a file closed after the fact: what was lost (kind, why, after_ns)

_INF = (math.inf, -math.inf)


def _vector(keys: tuple[str, ...], values, key: str) -> dict:
    """{key: value} for every known value: NaN (unknown) is left out; an infinity is an error."""
    try:
        if math.isfinite(math.fsum(values)):  # the usual case: every value known, one C call
            return dict(zip(keys, values))
    except TypeError:
        raise ValueError(f"{key} = {values!r} is not a list of numbers") from None
    except (ValueError, OverflowError):
        pass  # +inf and -inf, or a sum too large for a float: look at each value
    out = {}
    for k, v in zip(keys, values):
        if v in _INF:
            raise ValueError(f"{key} = {list(values)} holds an infinity, which JSON cannot hold")
        if v == v:
            out[k] = v
    return out


def _finite(values: list) -> bool:
    try:
        return math.isfinite(math.fsum(values))
    except (TypeError, ValueError, OverflowError):  # not all numbers, or +inf and -inf: a closer look
        return all(type(v) is not float or math.isfinite(v) for v in values)


def encode(topic: str, message: dict) -> dict:
    """The in-memory record (lists, NaN, None) as the logged message of form 2.

    ValueError for what JSON cannot hold (an infinity, NaN in a required number);
    the rotating recorder drops such a message with a recording_error event. A cycle's
    detail fields (qtsd.record, Field.detail) are left out here: ``encode_cycle`` gives them.
    """
    if topic == "/qtsd/cycle":
        return encode_cycle(message, detail_too=False)[0]
    if topic == "/qtsd/sim/plant":  # every dry-run cycle: the code compiled for its keys, as a cycle's
        encoder = _PLANT_COMPILED.for_keys(tuple(message), False)
        if encoder is not None:
            try:
                return encoder(message)[0]
            except NOT_TAKEN:
                pass  # a NaN or an infinity: encode_each_key says what is left out or refused
    return encode_each_key(topic, message)


def encode_each_key(topic: str, message: dict) -> dict:
    """``encode`` of a message of another topic than the cycle's, key by key: every rule for every value."""
    vectors = VECTORS.get(topic, {})
    out = {}
    for key, value in message.items():
        if value is None:
            continue  # no fault, no fallback, flows not known: left out
        keys = vectors.get(key)
        if keys is not None:
            if len(value) != len(keys):
                raise ValueError(f"{key} has {len(value)} values, not {len(keys)}")
            value = _vector(keys, value, key)
        elif type(value) is float and not math.isfinite(value):
            if value != value and key not in _REQUIRED.get(topic, ()):
                continue  # an unknown optional number: left out
            raise ValueError(f"{key} = {value} is not a JSON number")
        elif type(value) is list and value and type(value[0]) is float and not _finite(value):
            # a list of numbers that is not a vector above has no way to say "unknown"
            raise ValueError(f"{key} = {value} holds a number JSON cannot hold")
        out[key] = value
    if topic == "/qtsd/event" and "data" in out:
        out["data"] = to_logged(out["data"])  # flows per pump, a None left out
    return out


_LEFT_OUT = object()  # what a field's encoder gives for a value the message leaves out (unknown)


# (rounding without a call: qtsd.recording.compiled_encoder says how, and why it is round()'s to the bit)
_scale, _limit, _TO_INTEGER = scale, limit, TO_INTEGER


def _vector_encoder(keys: tuple[str, ...], key: str, digits: int | None):
    n, scale = len(keys), _scale(digits)
    limit, to_integer = _limit(scale), _TO_INTEGER

    def closer_look(values):
        """Not every value a known number within the limit: NaN left out, an infinity or a wrong length refused."""
        if len(values) != n:
            raise ValueError(f"{key} has {len(values)} values, not {n}")
        out = _vector(keys, values, key)
        return out if scale is None else {k: ((v * scale + to_integer) - to_integer) / scale if -limit < v < limit
                                          else v for k, v in out.items()}

    # The usual case, every value known, with no call at all (the recorder pays for each, every cycle): the
    # per-tank and per-pump vectors (four and two values) as dict displays (_four_encoder, _two_encoder).
    if n == 4:
        return _four_encoder(keys, scale, closer_look)
    if n == 2:
        return _two_encoder(keys, scale, closer_look)

    def encode_vector(values):
        try:
            total = fsum(values)
            if total - total == 0.0 and len(values) == n:
                if scale is None:
                    return dict(zip(keys, values))
                return dict(zip(keys, [((v * scale + to_integer) - to_integer) / scale if -limit < v < limit
                                       else v for v in values]))
        except (TypeError, ValueError, OverflowError):
            pass  # not numbers, not one per key, or +inf and -inf: a closer look
        return closer_look(values)
    return encode_vector


def _four_encoder(keys: tuple[str, ...], scale: float | None, closer_look):
    """A per-tank vector's encoder: four known values within the limit as a dict display, else closer_look.
    A NaN or an infinity in the sum times 0 leaves NaN; a list of another length, or of what is not a
    number, raises."""
    k0, k1, k2, k3 = keys
    limit, to_integer = _limit(scale), _TO_INTEGER

    def encode_four(values):
        try:
            a, b, c, d = values
            finite = (a + b + c + d) * 0.0 == 0.0
        except (TypeError, ValueError):  # (strings add up, and then do not multiply by a float)
            return closer_look(values)
        if not finite:
            return closer_look(values)
        if scale is None:
            return {k0: a, k1: b, k2: c, k3: d}
        if -limit < a < limit and -limit < b < limit and -limit < c < limit and -limit < d < limit:
            return {k0: ((a * scale + to_integer) - to_integer) / scale,
                    k1: ((b * scale + to_integer) - to_integer) / scale,
                    k2: ((c * scale + to_integer) - to_integer) / scale,
                    k3: ((d * scale + to_integer) - to_integer) / scale}
        return closer_look(values)
    return encode_four


def _two_encoder(keys: tuple[str, ...], scale: float | None, closer_look):
    """A per-pump vector's encoder: two known values within the limit as a dict display, else closer_look."""
    k0, k1 = keys
    limit, to_integer = _limit(scale), _TO_INTEGER

    def encode_two(values):
        try:
            a, b = values
            finite = (a + b) * 0.0 == 0.0
        except (TypeError, ValueError):  # (strings add up, and then do not multiply by a float)
            return closer_look(values)
        if not finite:
            return closer_look(values)
        if scale is None:
            return {k0: a, k1: b}
        if -limit < a < limit and -limit < b < limit:
            return {k0: ((a * scale + to_integer) - to_integer) / scale,
                    k1: ((b * scale + to_integer) - to_integer) / scale}
        return closer_look(values)
    return encode_two


def _rows_encoder(keys: tuple[str, ...], key: str):
    return lambda rows: [_vector(keys, row, key) for row in rows]


class _Number(float):
    """A number field's encoder, handled in encode_cycle's loop (no call): its scale (0: every digit)."""

    required: bool
    limit: float  # |x| below it rounds through _TO_INTEGER (0.0: every digit kept)


def _number(f) -> _Number:
    number = _Number(_scale(f.digits) or 0.0)
    number.required = f.name in CYCLE_REQUIRED
    number.limit = _limit(_scale(f.digits))
    return number


_AS_IS = object()  # a field logged as it is: a string, a boolean, a count, a list of strings


def _field_encoder(f):
    """The one function that turns a field's in-memory value into its logged one (or _AS_IS)."""
    if f.vector:
        return _vector_encoder(f.vector, f.name, f.digits)
    if f.rows:
        return _rows_encoder(f.rows, f.name)
    if f.schema.get("type") == "number":
        return _number(f)
    return _AS_IS


# Precomputed once from the table: a cycle's encoding is one dict look-up and at most one call per field.
class _Encoders(dict):
    def __missing__(self, key):
        return None  # a field the table does not have


_CYCLE_ENCODERS = _Encoders({f.name: _field_encoder(f) for f in CYCLE_FIELDS})
_DETAIL = frozenset(f.name for f in CYCLE_FIELDS if f.detail)


def encode_cycle(message: dict, detail_too: bool = True) -> tuple[dict, dict]:
    """A cycle record as its logged /qtsd/cycle message and its detail fields (encoded; {}: none, or
    ``detail_too`` false: they are not logged, so not encoded either, which saves the plan's rows).

    ValueError as ``encode``. A field the table does not have is logged as it is (the schema's
    ``additionalProperties: false`` is the reader's and the viewer's to hold it to). A regular cycle goes
    through the code compiled for its keys (qtsd.recording.compiled_encoder), any other through
    ``encode_each_field``: the same message either way.
    """
    encoder = _CYCLE_COMPILED.for_keys(tuple(message), detail_too)
    if encoder is not None:
        try:
            return encoder(message)
        except NOT_TAKEN:
            pass  # a value only the field-by-field encoder takes, or refuses saying why
    return encode_each_field(message, detail_too)


_CYCLE_COMPILED = CompiledEncoders(CYCLE_FIELDS, lambda field: _CYCLE_ENCODERS[field.name])
_PLANT_COMPILED = CompiledEncoders(PLANT_FIELDS)


def encode_each_field(message: dict, detail_too: bool = True) -> tuple[dict, dict]:
    """``encode_cycle`` field by field: every rule for every value, an irregular one included."""
    out, detail = {}, {}
    encoders, as_is, left_out, details = _CYCLE_ENCODERS, _AS_IS, _LEFT_OUT, _DETAIL
    for key, value in message.items():
        if not detail_too and key in details:
            continue
        if value is None:
            if key == "previous_flows_m3s":
                out[key] = {}  # unknown, which is not the same as a record without the field
            continue  # no fault, no fallback: left out
        encoder = encoders[key]  # (None for a field the table does not have)
        if encoder is as_is:
            out[key] = value
            continue
        if type(encoder) is _Number:
            if type(value) is float and value - value != 0.0:  # not finite (no call: the recorder pays for each)
                if value != value and not encoder.required:
                    continue  # an unknown optional number: left out
                raise ValueError(f"{key} = {value} is not a JSON number")
            if -encoder.limit < value < encoder.limit:
                value = ((value * encoder + _TO_INTEGER) - _TO_INTEGER) / encoder
            (detail if key in details else out)[key] = value
            continue
        if encoder is not None:
            value = encoder(value)
            if value is left_out:
                continue
        elif type(value) is float and not math.isfinite(value):
            if value == value:
                raise ValueError(f"{key} = {value} is not a JSON number")
            continue  # an unknown number of a field the table does not have: left out
        elif type(value) is list and value and type(value[0]) is float and not _finite(value):
            raise ValueError(f"{key} = {value} holds a number JSON cannot hold")
        (detail if key in details else out)[key] = value
    return out, detail


def sync_directory(directory: Path) -> None:
    """fsync(2) ``directory``, so that a file just created, renamed or replaced in it keeps its name after a
    power cut: the file's own fsync "does not necessarily ensure that the entry in the directory containing
    the file has also reached disk; for that an explicit fsync() on a file descriptor for the directory is
    also needed" (Linux's fsync(2), NOTES)."""
    fd = os.open(directory, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


LOCK_WAIT_S = 0.05  # how long a lock is asked for again: a reader's check holds it for microseconds
BUSY = "another qtsd is writing this log"


def open_held(path: Path, wait_s: float = LOCK_WAIT_S):
    """``path`` created or emptied for writing, under an exclusive flock(2) held until it is closed.

    The file is emptied only once the lock is ours, so a file another qtsd is writing is left whole
    (BlockingIOError, "another qtsd is writing this log"). Whoever deletes a file it finds (retention,
    repair) takes the lock first (qtsd.recording.compaction.remove_if_abandoned); so once locked, the
    path must still name this file, or it was deleted in between and a new one is made.
    """
    deadline = time.monotonic() + wait_s
    while True:
        # read as well as written: the recorder reads its chunk indexes back as it closes (qtsd.recording.summary)
        fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o666)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            if time.monotonic() >= deadline:
                raise BlockingIOError(errno.EAGAIN, BUSY, str(path)) from None
            time.sleep(0.005)
            continue
        except BaseException:
            os.close(fd)
            raise
        try:
            st = os.fstat(fd)
            if os.stat(path).st_ino == st.st_ino:
                if stat.S_ISREG(st.st_mode):  # (a device such as /dev/null is not emptied, as "wb" does not)
                    os.ftruncate(fd, 0)
                return os.fdopen(fd, "wb")
        except FileNotFoundError:
            pass
        except BaseException:
            os.close(fd)
            raise
        os.close(fd)  # deleted between our open and our lock: make it again


def _probe(path: Path, operation: int):
    """An open descriptor of ``path`` under a lock taken without waiting; None when its writer holds it."""
    fd = os.open(path, os.O_RDONLY | os.O_CLOEXEC | os.O_NONBLOCK)  # (O_NONBLOCK: a FIFO must not block us)
    try:
        fcntl.flock(fd, operation | fcntl.LOCK_NB)
    except BlockingIOError:
        os.close(fd)
        return None
    except BaseException:
        os.close(fd)
        raise
    return fd


def writer_gone(path: Path) -> bool:
    """No writer holds ``path`` (open_held): the one that made it finished it or was killed.

    A shared lock, taken and let go at once: the writer is never kept waiting (open_held asks again)."""
    try:
        fd = _probe(path, fcntl.LOCK_SH)
    except OSError:
        return False
    if fd is not None:
        os.close(fd)
    return fd is not None


def remove_if_abandoned(path: Path) -> bool:
    """Delete ``path`` only when no writer holds it: a killed compaction's temporary, a headless file, an
    old log. True when it is gone; False when its writer is at work, or it was replaced as we looked."""
    try:
        fd = _probe(path, fcntl.LOCK_EX)
    except FileNotFoundError:
        return True
    except OSError:
        return False
    if fd is None:
        return False
    try:
        if os.stat(path).st_ino != os.fstat(fd).st_ino:
            return False  # renamed over since we opened it: what is there now is another file
        os.unlink(path)
        return True
    except FileNotFoundError:
        return True
    except OSError:
        return False
    finally:
        os.close(fd)


class Recorder:
    """One MCAP log file.

    ``write`` adds a message to the chunk being built in memory; ``commit``
    closes that chunk, writes it and flushes the file, so that what was
    written so far survives a SIGKILL of the process (the kernel keeps the
    page cache). With ``fsync`` it also survives a power cut, at the cost of
    a disk write per commit (and the directory is fsynced once the file is made). Between commits a chunk is also closed when it
    passes ``chunk_size_bytes``. A killed file has no footer and no summary:
    qtsd.recording.reader reads it to its last complete chunk. Memory does not grow
    with the chunks: their indexes are read back from the file as it is closed
    (qtsd.recording.summary).

    Errors of the file (OSError) are raised to the caller; RotatingRecorder
    is the one that turns them into a fault instead.
    """

    def __init__(self, path: str | Path, start_epoch_ns: int, metadata: dict[str, str], *,
                 fsync: bool = False, file_metadata: dict[str, str] | None = None,
                 chunk_size_bytes: int = 1024 * 1024, detail: bool = False):
        self.path = Path(path)
        self._fsync = fsync
        self.detail = detail  # the cycle's detail fields on their own channel (recorder.detail)
        # held until close: `qtsd repair`, the next run's repair and retention leave a file being written alone
        self._file = open_held(self.path)
        try:
            if fsync:
                sync_directory(self.path.parent)  # the new file's name too survives a power cut, once an hour
            # mcap Writer's bytes with less Python a message, and no chunk index kept in memory (a chunk a cycle)
            self._writer = McapWriter(self._file, chunk_size=chunk_size_bytes)
            self._writer.start(profile="", library=f"qtsd {__version__}")
            self._start_ns = start_epoch_ns
            self._channels: dict[str, int] = {}
            self._sequence = 0
            self._chunks = 0
            self._summary_bytes = 0  # the schemas and channels the summary repeats at close
            for topic, schema in TOPICS.items():
                if topic == DETAIL_TOPIC and not detail:
                    continue
                data = json.dumps(schema).encode()
                self._summary_bytes += len(data) + SUMMARY_BYTES_PER_TOPIC
                sid = self._writer.register_schema(name=str(schema["title"]), encoding="jsonschema", data=data)
                self._channels[topic] = self._writer.register_channel(topic=topic, message_encoding="json",
                                                                      schema_id=sid)
            self._writer.add_metadata(RUN_METADATA, {**metadata, LOG_FORMAT_KEY: LOG_FORMAT})
            if file_metadata:
                self._writer.add_metadata(FILE_METADATA, file_metadata)
        except BaseException:
            self._file.close()
            raise

    def write(self, topic: str, t_s: float, message: dict) -> None:
        stamp = self._start_ns + int(round(t_s * 1e9))
        if topic == "/qtsd/cycle":
            logged, detail = encode_cycle(message, self.detail)
            self._add(topic, stamp, logged)
            if detail and self.detail:
                self._add(DETAIL_TOPIC, stamp, {"t_s": logged["t_s"], **detail})
        else:
            self._add(topic, stamp, encode(topic, message))

    def _add(self, topic: str, stamp: int, logged: dict) -> None:
        self._sequence += 1
        self._writer.add_message(self._channels[topic], log_time=stamp, publish_time=stamp, sequence=self._sequence,
                                 data=orjson.dumps(logged, option=orjson.OPT_SERIALIZE_NUMPY))

    def event(self, t_s: float, kind: str, detail: str, data: dict | None = None) -> None:
        """``detail``: a sentence; ``data``: the event's facts as fields (qtsd.runtime.events), or None."""
        self.write("/qtsd/event", t_s, {"t_s": t_s, "kind": kind, "detail": detail, "data": data})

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
        """What the file will hold once closed: its bytes so far plus the summary that close() adds (the
        chunk indexes, and the schemas and channels again)."""
        return self._file.tell() + INDEX_BYTES_PER_CHUNK * self._chunks + self._summary_bytes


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
