"""The summary's chunk indexes read back from the file as it is closed: the recorder keeps none in memory.

mcap's Writer (1.x) keeps a ChunkIndex object for every chunk it writes, about 570 B with its dict
and integers, until ``finish`` writes them into the summary; so did the recorder while it wrote through
that Writer (qtsd.recording.mcap_writer has taken its place). The daemon closes a chunk every cycle
(so that a SIGKILL loses no committed cycle), so a file of 100 h at the 4 s period held 90,000 of
them, 50 MB (`qtsd run --log FILE`; the hourly files of `--log-dir` held up to 900, 0.5 MB).

Every field of a Chunk Index is in the data section already, so nothing needs keeping. From the MCAP
specification (github:foxglove/mcap, website/docs/spec/index.md; mcap.dev/spec):
- "Chunk (op=0x06)": message_start_time, message_end_time, uncompressed_size (uint64 each),
  uncompressed_crc (uint32), compression (String: uint32 length, bytes), records (uint64 length, bytes);
- "Message Index (op=0x07)": channel_id (uint16), then its records; "A sequence of Message Index records
  occurs immediately after each chunk";
- "Chunk Index (op=0x08)": chunk_start_offset and chunk_length (the Chunk record with its opcode and
  length), message_index_offsets (each channel's Message Index record, from the start of the file),
  message_index_length (all of them together), compression, compressed_size (the length of ``records``)
  and uncompressed_size.
``ChunkIndexesOnDisk`` is the recorder's list of them: ``append`` only counts, and the iteration
``finish`` makes reads each chunk's index back from the file, one at a time, so the summary is byte for
byte what mcap's Writer writes from its own list (tests/recording/test_mcap_writer.py).
"""

from __future__ import annotations

import os
import struct
from typing import BinaryIO, Iterator

from mcap.records import ChunkIndex

OP_CHUNK, OP_MESSAGE_INDEX = 0x06, 0x07
_RECORD = struct.Struct("<BQ")  # opcode, length of the content
_CHUNK_FIXED = struct.Struct("<QQQII")  # start and end times, uncompressed size and CRC, compression's length
_WINDOW_BYTES = 1 << 16  # read ahead: a cycle's chunk and its message index are about 1 kB


class _Window:
    """Bytes of a file at given offsets, read ahead with pread(2) (the file position is the writer's)."""

    def __init__(self, fd: int):
        self._fd, self._base, self._data = fd, 0, b""

    def view(self, offset: int, size: int) -> tuple[bytes, int]:
        """The window holding ``size`` bytes from ``offset``, and where they start in it."""
        if offset < self._base or offset + size > self._base + len(self._data):
            self._base, self._data = offset, os.pread(self._fd, max(size, _WINDOW_BYTES), offset)
            if len(self._data) < size:
                raise OSError(f"the log ends inside a record at byte {offset}")
        return self._data, offset - self._base


class ChunkIndexesOnDisk:
    """In place of mcap Writer's list of ChunkIndex: counts them, and reads them back from ``file`` when asked."""

    def __init__(self, file: BinaryIO):
        self._file = file
        self._count = 0

    def append(self, _index: ChunkIndex | None = None) -> None:
        self._count += 1  # (the writer's own index, if it made one, let go at once: the file holds every field of it)

    def __len__(self) -> int:
        return self._count

    def __iter__(self) -> Iterator[ChunkIndex]:
        self._file.flush()  # what the Writer has written so far, into the file for pread to see
        end = os.fstat(self._file.fileno()).st_size
        window = _Window(self._file.fileno())
        offset, index, found = 8, None, 0  # after the magic: the Header, metadata, chunks and their indexes
        while offset + _RECORD.size <= end:
            data, i = window.view(offset, _RECORD.size)
            op, length = _RECORD.unpack_from(data, i)
            if op == OP_MESSAGE_INDEX and index is not None:
                data, i = window.view(offset, _RECORD.size + 2)
                (channel_id,) = struct.unpack_from("<H", data, i + _RECORD.size)
                index.message_index_offsets[channel_id] = offset
                index.message_index_length += _RECORD.size + length
            else:
                if index is not None:
                    yield index
                    found += 1
                index = self._chunk_at(window, offset, length) if op == OP_CHUNK else None
            offset += _RECORD.size + length
        if index is not None:
            yield index
            found += 1
        if found != self._count:
            raise OSError(f"{self._count} chunks written, {found} found in the file as it was closed")

    @staticmethod
    def _chunk_at(window: _Window, offset: int, length: int) -> ChunkIndex:
        data, i = window.view(offset, _RECORD.size + _CHUNK_FIXED.size)
        start, end, uncompressed, _crc, name_bytes = _CHUNK_FIXED.unpack_from(data, i + _RECORD.size)
        at = offset + _RECORD.size + _CHUNK_FIXED.size
        data, i = window.view(at, name_bytes + 8)
        compression = bytes(data[i:i + name_bytes]).decode()
        (records_bytes,) = struct.unpack_from("<Q", data, i + name_bytes)
        return ChunkIndex(message_start_time=start, message_end_time=end, chunk_start_offset=offset,
                          chunk_length=_RECORD.size + length, message_index_offsets={}, message_index_length=0,
                          compression=compression, compressed_size=records_bytes, uncompressed_size=uncompressed)
