"""Reading qtsd logs: one MCAP file, or a directory of rotated files, as one run.

Shared by replay, export, plot and identify. A file whose writer was killed
(no footer, no summary, a torn last chunk) is read up to its last complete
chunk and marks the run ``truncated``; anything else that is not a qtsd log
is one ``QtsdError`` naming the file and the fault.

Records are read in file order with the mcap StreamReader, which needs no
summary section: that is what makes a killed file readable.
"""

from __future__ import annotations

import json
import math
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path

from mcap.exceptions import InvalidMagic, McapError
from mcap.records import Channel, Footer, Message, Metadata
from mcap.stream_reader import StreamReader

from .config import Config, parse_config
from .errors import ConfigError, QtsdError
from .recorder import FILE_METADATA, LOG_FORMAT, LOG_FORMAT_KEY, OPTIONAL_NONE, ROWS, RUN_METADATA, VECTORS

try:  # zstandard raises its own error type for a torn compressed chunk
    from zstandard import ZstdError
except ImportError:  # pragma: no cover - zstandard is a dependency
    ZstdError = McapError

# What a torn tail of a killed file can raise inside the mcap reader.
_TORN = (McapError, EOFError, struct.error, ZstdError, zlib.error, ValueError, UnicodeDecodeError)


@dataclass
class Run:
    """One run of qtsd, decoded. Times are seconds since the run started (``t_s``)."""

    metadata: dict[str, str]
    config: Config
    files: list[Path]
    truncated: bool  # a file ended without its footer (the writer was killed) or was torn
    cycles: list[dict] = field(default_factory=list)  # /qtsd/cycle, NaN where the log has null
    events: list[dict] = field(default_factory=list)  # /qtsd/event: t_s, kind, detail
    plant: list[dict] = field(default_factory=list)  # /qtsd/sim/plant (dry runs only)
    # Every message in log order as (topic, message): replay needs events and cycles interleaved.
    messages: list[tuple[str, dict]] = field(default_factory=list, repr=False)
    start_epoch_ns: int = 0  # wall-clock time of t_s = 0: log_time = start_epoch_ns + t_s * 1e9

    @property
    def controller(self) -> str:
        return self.metadata.get("controller", self.config.controller.kind)


@dataclass
class _File:
    path: Path
    metadata: dict[str, str]
    file_metadata: dict[str, str]
    messages: list[tuple[int, str, dict]]  # (log_time_ns, topic, message)
    truncated: bool


def _decode(topic: str, data: bytes, where: str) -> dict:
    try:
        message = json.loads(data)
    except (ValueError, UnicodeDecodeError) as e:
        raise QtsdError(f"{where}: a {topic} message is not JSON: {e}") from None
    if not isinstance(message, dict):
        raise QtsdError(f"{where}: a {topic} message is not a JSON object")
    return to_record(topic, message)


def _numbers(values: list) -> list:
    return [math.nan if v is None else v for v in values]


def to_record(topic: str, message: dict) -> dict:
    """A logged message of either form as the in-memory record: lists, NaN where unknown, None.

    Form 2 (qtsd.recorder.LOG_FORMAT): per-tank and per-pump objects, a key left out where the
    value is unknown, a field left out for None. Form 1 (qtsd 0.1.0): lists holding null.
    """
    nan = math.nan
    vectors = VECTORS.get(topic, {})
    form2 = isinstance(message.get("levels_m"), dict)
    for key, keys in vectors.items():
        value = message.get(key)
        if isinstance(value, dict):
            message[key] = [value.get(k, nan) for k in keys]
        elif isinstance(value, list):
            message[key] = _numbers(value)
    for key, keys in ROWS.get(topic, {}).items():
        value = message.get(key)
        if isinstance(value, list):
            message[key] = [[row.get(k, nan) for k in keys] if isinstance(row, dict)
                            else _numbers(row) if isinstance(row, list) else row for row in value]
    if form2 and topic == "/qtsd/cycle":
        previous = message.get("previous_flows_m3s")
        if isinstance(previous, list) and all(v != v for v in previous):
            message["previous_flows_m3s"] = None  # {}: not known, as the record had it
        for key in OPTIONAL_NONE:
            message.setdefault(key, None)
    return message


def _read_file(path: Path) -> _File:
    try:
        stream = path.open("rb")
    except FileNotFoundError:
        raise QtsdError(f"{path}: no such file") from None
    except OSError as e:
        raise QtsdError(f"{path}: cannot read: {e.strerror or e}") from None
    channels: dict[int, str] = {}
    metadata: dict[str, str] | None = None
    file_metadata: dict[str, str] = {}
    messages: list[tuple[int, str, dict]] = []
    footer = False
    records = 0
    with stream:
        try:
            for record in StreamReader(stream, skip_magic=False, record_size_limit=1 << 28).records:
                records += 1
                if isinstance(record, Channel):
                    channels[record.id] = record.topic
                elif isinstance(record, Message):
                    topic = channels.get(record.channel_id)
                    if topic is None:
                        raise QtsdError(f"{path}: a message on channel {record.channel_id}, which was never declared")
                    messages.append((record.log_time, topic, _decode(topic, record.data, str(path))))
                elif isinstance(record, Metadata):
                    if record.name == RUN_METADATA:
                        metadata = dict(record.metadata)
                    elif record.name == FILE_METADATA:
                        file_metadata = dict(record.metadata)
                elif isinstance(record, Footer):
                    footer = True
        except QtsdError:
            raise
        except InvalidMagic:
            raise QtsdError(f"{path}: not an MCAP file (it does not start with the MCAP magic)") from None
        except _TORN as e:
            if records == 0:  # not even a header: this is no MCAP file at all
                raise QtsdError(f"{path}: not an MCAP file ({e})") from None
            # A killed writer leaves a torn tail: keep everything before it.
        except OSError as e:
            raise QtsdError(f"{path}: cannot read: {e.strerror or e}") from None
    if metadata is None:
        raise QtsdError(f"{path}: not a qtsd log (no '{RUN_METADATA}' metadata record)")
    return _File(path, metadata, file_metadata, messages, truncated=not footer)


def log_files(path: str | Path) -> list[Path]:
    """The MCAP files of a log path: the file itself, or a directory's *.mcap in name (= start time) order."""
    path = Path(path)
    if path.is_dir():
        files = sorted(p for p in path.iterdir() if p.suffix == ".mcap" and p.is_file())
        if files:
            return files
        runs = sorted(p for p in path.glob("run-*") if p.is_dir() and any(p.glob("*.mcap")))
        if len(runs) == 1:  # the recorder's directory, with a single run in it
            return log_files(runs[0])
        if runs:
            raise QtsdError(f"{path}: holds {len(runs)} runs ({runs[0].name} ... {runs[-1].name}); "
                            "give the directory of one run")
        raise QtsdError(f"{path}: a directory with no .mcap files")
    if not path.exists():
        raise QtsdError(f"{path}: no such file or directory")
    return [path]


def read_run(path: str | Path) -> Run:
    """Read one log file, or a directory of the rotated files of one run, as one run."""
    files = [_read_file(p) for p in log_files(path)]
    runs = {f.file_metadata.get("run_start_utc", str(f.path)) for f in files}
    if len(runs) > 1:
        raise QtsdError(f"{path}: holds files of {len(runs)} runs ({', '.join(sorted(runs))}); "
                        "give one file or the directory of one run")
    first = files[0]
    for f in files:  # form 1 (qtsd 0.1.0) has no log_format; both forms decode to the same records
        if f.metadata.get(LOG_FORMAT_KEY, "1") not in ("1", LOG_FORMAT):
            raise QtsdError(f"{f.path}: log format {f.metadata[LOG_FORMAT_KEY]!r}, which this qtsd cannot read "
                            f"(it reads formats 1 to {LOG_FORMAT}): a log of a newer qtsd?")
    try:
        config = parse_config(json.loads(first.metadata["config"]), f"{first.path}: recorded configuration")
    except KeyError:
        raise QtsdError(f"{first.path}: the '{RUN_METADATA}' metadata has no 'config'") from None
    except ValueError as e:  # not JSON
        raise QtsdError(f"{first.path}: the recorded configuration is not JSON: {e}") from None
    except ConfigError as e:
        raise QtsdError(f"{e} (a log of another qtsd version?)") from None
    run = Run(metadata=first.metadata, config=config, files=[f.path for f in files],
              truncated=any(f.truncated for f in files))
    per_topic = {"/qtsd/cycle": run.cycles, "/qtsd/event": run.events, "/qtsd/sim/plant": run.plant}
    # Files are in start-time order and each is written in time order: concatenating keeps log order.
    for f in files:
        for log_time_ns, topic, message in f.messages:
            if not run.messages and isinstance(message.get("t_s"), (int, float)):
                run.start_epoch_ns = log_time_ns - int(round(message["t_s"] * 1e9))
            run.messages.append((topic, message))
            if topic in per_topic:
                per_topic[topic].append(message)
    return run


def field_array(cycles: list[dict], key: str, width: int):
    """One field of every cycle as a (cycles x width) numpy array; NaN where a cycle lacks it or has null."""
    import numpy as np

    out = np.full((len(cycles), width), np.nan)
    for i, c in enumerate(cycles):
        v = c.get(key)
        if isinstance(v, list) and len(v) == width:
            out[i] = [np.nan if x is None else x for x in v]
    return out
