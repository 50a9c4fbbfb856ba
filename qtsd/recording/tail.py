"""An MCAP file read as its writer grows it: each poll gives the records committed since the last one.

The recorder commits a cycle as one flushed chunk (qtsd.recording.writer), so
a reader that stops at the last complete record and resumes there sees every
cycle a moment after it is committed. Records are the MCAP specification's
``<opcode u8><length u64><body>`` (github:foxglove/mcap, website/docs/spec/index.md),
walked by qtsd.recording.logfile; a torn tail (a chunk half written) stays in the
buffer until the rest of it arrives.

Only reads: the file is opened read-only and never locked, so the writer
never waits for a reader. The open descriptor keeps the file even when the
recorder's compaction replaces it by a rename, or retention deletes it.
"""

from __future__ import annotations

import os
import struct
from pathlib import Path

from qtsd.errors import QtsdError
from qtsd.recording.logfile import (KNOWN_OPS, MAGIC, MAX_UNCOMPRESSED_BYTES, OP_DATA_END, OP_FOOTER, Loss, RawMessage,
                                    WalkedFile, _Bad, _Walk, regular_file)

READ_BYTES = 1 << 20  # at most this much is read per poll: a follower far behind catches up in steps
MAX_RECORD_BYTES = MAX_UNCOMPRESSED_BYTES  # a longer record is a corrupt length: the file is given up


class FileTail:
    """One MCAP file, possibly still being written. ``poll()`` returns the messages committed since."""

    def __init__(self, path: str | Path):
        self.path = Path(path)
        regular_file(self.path)  # a FIFO would never end
        try:
            self._fd = os.open(self.path, os.O_RDONLY | os.O_CLOEXEC | os.O_NONBLOCK)
        except OSError as e:
            raise QtsdError(f"{path}: cannot read: {e.strerror or e}") from None
        self._inode = os.fstat(self._fd).st_ino
        self._walk = _Walk(self.path, b"")
        self._buffer = b""
        self._pos = 0  # bytes of the file consumed into the buffer
        self._started = False  # the magic was read
        self.finished = False  # the Footer (or Data End) was read: its writer closed it
        self.broken: str | None = None  # why the rest of this file cannot be read

    @property
    def file(self) -> WalkedFile:
        """What was read so far: schemas, channels, metadata (messages are handed out by poll)."""
        return self._walk.f

    @property
    def losses(self) -> list[Loss]:
        return self._walk.f.losses

    def replaced(self) -> bool:
        """The path now names another file (a new run with the same --log), or none."""
        try:
            return os.stat(self.path).st_ino != self._inode
        except OSError:
            return True

    def truncated(self) -> bool:
        """The file shrank below what was read: it was reopened with "wb" (a new run, the same path)."""
        return os.fstat(self._fd).st_size < self._pos

    def changed(self) -> bool:
        """Its size is not what was read: for a file whose footer was read, it was written anew."""
        return os.fstat(self._fd).st_size != self._pos

    def poll(self) -> list[RawMessage]:
        """The messages of every record completed since the last poll, in file order."""
        if self.finished or self.broken:
            return []
        messages: list[RawMessage] = []
        while True:
            data = os.pread(self._fd, READ_BYTES, self._pos)
            if not data:
                break
            self._pos += len(data)
            self._buffer += data
            self._parse(messages)
            if self.finished or self.broken or len(data) < READ_BYTES:
                break
            if len(messages) > 10000:
                break  # far behind: give the caller what there is, the rest comes with the next poll
        return messages

    def _parse(self, out: list[RawMessage]) -> None:
        b, pos = self._buffer, 0
        if not self._started:
            if len(b) < len(MAGIC):
                return
            if not b.startswith(MAGIC):
                self.broken = "not an MCAP file (it does not start with the MCAP magic)"
                return
            self._started, pos = True, len(MAGIC)
        walk = self._walk
        while pos + 9 <= len(b):
            op = b[pos]
            (length,) = struct.unpack_from("<Q", b, pos + 1)
            if op not in KNOWN_OPS or length > MAX_RECORD_BYTES:
                self.broken = f"an unreadable record at byte {self._pos - len(b) + pos}"
                walk.lose("corrupt", self.broken)
                break
            end = pos + 9 + length
            if end > len(b):
                break  # the rest of the record is not written yet
            kept = len(walk.f.messages)
            try:
                walk.record(op, b[pos + 9:end], False)
            except (_Bad, struct.error, UnicodeDecodeError) as e:
                del walk.f.messages[kept:]  # a chunk is kept or lost whole, as logfile.walk does
                walk.lose("corrupt", f"a record (op 0x{op:02x}) cannot be read: {e}")
            walk.f.records += 1
            pos = end
            if op in (OP_FOOTER, OP_DATA_END):  # what follows is the summary: it repeats the data
                self.finished = True
                break
        out += walk.f.messages
        walk.f.messages = []
        self._buffer = b"" if (self.finished or self.broken) else b[pos:]

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1

    def __del__(self):
        try:
            self.close()
        except OSError:
            pass
