"""Following the daemon's log as it is written: a run directory across rotations and runs, or one file.

The daemon writes ``DIRECTORY/run-<start>/qtsd-<start>-<part>.mcap``
(qtsd.recording.rotation), and names sort in time order. The follower reads the
newest file from its start, then each later file in name order, so a rotation,
however quick, loses no cycle, and a restart of the daemon (a new run
directory) is followed into the new run. A file is left for the next one once
its writer closed it (the footer was read) or, after a kill, once a later file
exists and it has been read to its end. With ``--log FILE`` the file is read
again from its start when the daemon's next run rewrites it. A file that its
writer left before its first cycle (killed as it made the file, 0 bytes or
cut inside its header: qtsd.recording.logfile) is skipped with one note, once
no writer holds it (qtsd.recording.writer.writer_gone).

It only reads (qtsd.recording.tail), from its own thread, at its own pace: the
daemon never knows it is there. (The one lock it asks, of a file with no
cycles, it lets go at once; a recorder that finds it taken asks again.)
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

from qtsd.config import Config, parse_config
from qtsd.errors import ConfigError, QtsdError
from qtsd.recording.logfile import read_headless
from qtsd.recording.reader import check_message, to_record
from qtsd.recording.tail import FileTail
from qtsd.recording.writer import FILE_METADATA, RUN_METADATA, TOPICS, writer_gone

SCAN_EVERY_S = 0.5  # a file that has not grown for this long: look for a later one


@dataclass
class Channel:
    """A channel as the log declares it: the Foxglove server publishes it the same way."""

    topic: str
    message_encoding: str
    schema_name: str
    schema_encoding: str
    schema: bytes


@dataclass
class LogFile:
    """A file the follower has started on, with its run's metadata and recorded configuration."""

    path: Path
    run: str  # the run's start (qtsd.file run_start_utc), or the path for a single file
    metadata: dict[str, str]
    config: Config | None
    channels: dict[str, Channel]


@dataclass
class LogMessage:
    """One message of the followed log, as logged and as decoded, with when the follower read it."""

    topic: str
    log_time_ns: int
    data: bytes  # the JSON as logged (the Foxglove server sends it on unchanged)
    record: dict  # as qtsd.recording.reader decodes it: lists, NaN where unknown
    received_s: float  # time.time() when the follower read it


class LogFollower:
    """``poll()`` reads what was committed since the last call and hands it to the callbacks."""

    def __init__(self, *, log_dir: str | Path | None = None, log_file: str | Path | None = None,
                 on_file: Callable[[LogFile], None], on_message: Callable[[LogMessage], None],
                 on_note: Callable[[str], None] = lambda text: None):
        if (log_dir is None) == (log_file is None):
            raise QtsdError("give one of --log-dir DIR and --log FILE")
        self.log_dir = Path(log_dir) if log_dir is not None else None
        self.log_file = Path(log_file) if log_file is not None else None
        self._on_file, self._on_message, self._on_note = on_file, on_message, on_note
        self._tail: FileTail | None = None
        self._announced: frozenset | None = None
        self._last_growth_s = 0.0
        self._last_scan_s = -1e9
        self._scanned = False  # the first look at the directory: start from the newest file there
        self._skipped: set[Path] = set()  # files killed before their first cycle, noted once
        self._fresh_skips: list[str] = []  # ... said with the status that follows their discovery
        self.status = "waiting for the log"
        if self.log_dir is not None and self.log_dir.exists() and not self.log_dir.is_dir():
            raise QtsdError(f"--log-dir {self.log_dir}: not a directory")

    # -- which file ------------------------------------------------------------
    def _files(self) -> list[Path]:
        if self.log_file is not None:
            return [self.log_file] if self.log_file.is_file() else []
        try:  # names are UTC times: path order is time order, run after run
            return sorted(p for p in self.log_dir.glob("run-*/qtsd-*.mcap") if p.is_file())
        except OSError:
            return []

    def _no_cycles(self, path: Path) -> bool:
        """A file whose writer was killed before its first cycle, and is gone: nothing in it to follow."""
        why = read_headless(path)
        if why is None or not writer_gone(path):
            return False
        if path not in self._skipped:
            self._skipped.add(path)
            self._fresh_skips.append(f"skipped {path}: {why}")
        return True

    def _say(self, status: str) -> None:
        """The follower's status, with the files it skipped since it last said one (one note)."""
        self.status = "; ".join([status, *self._fresh_skips])
        self._fresh_skips = []
        self._on_note(self.status)

    def _open(self, path: Path) -> None:
        if self._tail is not None:
            self._tail.close()
        try:
            self._tail = FileTail(path)
        except QtsdError as e:
            self._tail = None
            self.status = str(e)
            return
        self._announced: frozenset | None = None  # the topics announced for this file
        self._last_growth_s = time.monotonic()
        self._say(f"following {path}")

    def _next(self, now: float) -> None:
        """Move on to the next file, when there is one and the present one is done with."""
        self._last_scan_s = now
        files = self._files()
        first_look, self._scanned = not self._scanned, True
        if self._tail is None:
            if first_look:  # at start-up, the newest: what is being written now
                start = next((p for p in reversed(files) if not self._no_cycles(p)), None)
            else:  # the first run since we started waiting: from its first file
                start = next((p for p in files if p.parent == files[-1].parent and not self._no_cycles(p)), None)
            missing = self.log_dir is not None and not self.log_dir.exists()
            waiting = f"waiting for a log in {self.log_dir or self.log_file}" + (
                f": {self.log_dir} does not exist (yet)" if missing else "")
            if start is not None:
                self._open(start)
            elif self._fresh_skips or waiting != self.status:  # the page says what it waits for, once
                self._say(waiting)
            return
        if self.log_file is not None:
            tail = self._tail  # the next run rewrote the file: a new one, a shorter one, or a closed one that changed
            if tail.replaced() or tail.truncated() or (tail.finished and tail.changed()):
                self._read()
                self._open(self.log_file)
            return
        later = next((p for p in files if p > self._tail.path and not self._no_cycles(p)), None)
        if later is not None:
            self._read()  # the writer has moved on: whatever it committed here is read first
            self._open(later)
        elif self._fresh_skips:  # the file after this one was killed as it was made
            self._say(f"following {self._tail.path}")

    # -- reading ---------------------------------------------------------------
    def _announce(self) -> None:
        """The file's run and channels, once its metadata is read, and again when more channels appear
        (the metadata record can reach the disk before the chunk that declares the channels)."""
        f = self._tail.file
        metadata = next((dict(m) for name, m in f.metadata if name == RUN_METADATA), None)
        topics = frozenset(c[0] for c in f.channels.values())
        if metadata is None or topics == self._announced:
            return  # the metadata comes with the first commit
        file_meta = next((dict(m) for name, m in f.metadata if name == FILE_METADATA), {})
        try:
            config = parse_config(json.loads(metadata["config"]), f"{self._tail.path}: recorded configuration")
        except (KeyError, ValueError, RecursionError, ConfigError):
            config = None
            self._on_note(f"{self._tail.path}: its recorded configuration cannot be read; limits are not shown")
        channels = {}
        for topic, encoding, sid, _ in f.channels.values():
            name, schema_encoding, data = f.schemas.get(sid, ("", "", b""))
            channels[topic] = Channel(topic, encoding, name, schema_encoding, bytes(data))
        self._announced = topics
        self._on_file(LogFile(self._tail.path, file_meta.get("run_start_utc", str(self._tail.path)), metadata,
                              config, channels))

    def _read(self) -> int:
        tail = self._tail
        raw = tail.poll()
        self._announce()
        if tail.broken:
            self.status = f"{tail.path}: {tail.broken}"
        topics = {cid: c[0] for cid, c in tail.file.channels.items()} or \
            {i + 1: t for i, t in enumerate(TOPICS)}  # the chunk that declared them was lost
        now = time.time()
        for m in raw:
            topic = topics.get(m.channel_id)
            if topic is None:
                continue
            try:
                record = to_record(topic, json.loads(m.data))
                check_message(topic, record, f"{tail.path}: a {topic} message")
            except (ValueError, TypeError, RecursionError, QtsdError) as e:
                self._on_note(f"{tail.path}: a {topic} message is skipped: {e}")
                continue
            self._on_message(LogMessage(topic, m.log_time, m.data, record, now))
        if raw:
            self._last_growth_s = time.monotonic()
        return len(raw)

    def poll(self) -> int:
        """Read what is new; returns how many messages were handed out."""
        now = time.monotonic()
        if self._tail is None:
            if now - self._last_scan_s >= SCAN_EVERY_S:
                self._next(now)
            if self._tail is None:
                return 0
        n = self._read()
        done = self._tail.finished or self._tail.broken
        since_scan = now - self._last_scan_s
        # closed by its writer: the next file comes at once (a rotation); else only after a silence (a kill)
        if (done and since_scan >= 0.1) or (now - self._last_growth_s >= SCAN_EVERY_S and since_scan >= SCAN_EVERY_S):
            tail = self._tail
            self._next(now)
            if self._tail is not tail and self._tail is not None:
                n += self._read()
        return n

    def close(self) -> None:
        if self._tail is not None:
            self._tail.close()
