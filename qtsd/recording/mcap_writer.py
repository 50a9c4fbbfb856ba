"""The recorder's MCAP writer: the bytes mcap's Writer (1.x) writes for the same calls, with less Python a message.

The daemon records a message or two a cycle and closes a chunk every cycle. mcap's Writer pays
for each message a Message object, its field-by-field write into a BytesIO (start_record, write2,
write4, write8, seek back to patch the length) and its statistics, about 28 Python calls; and for
each chunk a new zstd compressor, a Chunk object and the same field-by-field writes again. Here a
message is one struct.pack and two appends, and a chunk one zstd call on a compressor kept for the
file and one write.

The records are written from the MCAP specification (mcap.dev/spec;
github:foxglove/mcap, docs/specification/README.md), little-endian, each record its opcode (uint8),
its content's length (uint64) and its content:
- "Message (op=0x05)": channel_id uint16, sequence uint32, log_time and publish_time (Timestamp,
  uint64), data (the rest of the record);
- "Chunk (op=0x06)": message_start_time, message_end_time (the earliest and latest log_time in the
  chunk), uncompressed_size uint64, uncompressed_crc uint32 (CRC32 of the uncompressed records),
  compression (String: uint32 length, UTF-8), records (uint64 length-prefixed bytes);
- "Message Index (op=0x07)": channel_id uint16, then Array<Tuple<Timestamp, uint64>> (uint32 byte
  length, then each message's log_time and offset from the start of the uncompressed records).
  "Exactly one Message Index record must exist in the sequence for every channel on which a message
  occurs inside the chunk", right after the chunk.
The records written once a file (Header, Schema, Channel, Metadata and the summary at close) are
mcap's own record classes (mcap.records), in the order its Writer writes them: the schemas and
channels open the first chunk, a metadata record goes straight into the data section with its index
kept for the summary. The chunk indexes of the summary are read back from the file at close
(qtsd.recording.summary), so memory does not grow with the chunks. tests/recording/test_mcap_writer.py
holds the file to be byte for byte what mcap's Writer writes for the same calls, and readable by
mcap's reader.
"""

from __future__ import annotations

import os
import stat
import struct
import zlib
from typing import BinaryIO, Iterable

import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (Channel, ChunkIndex, DataEnd, Footer, Header, McapRecord, Metadata, MetadataIndex, Schema,
                          Statistics, SummaryOffset)
from mcap.writer import MCAP0_MAGIC

from qtsd.recording.summary import ChunkIndexesOnDisk

OP_MESSAGE, OP_CHUNK, OP_MESSAGE_INDEX = 0x05, 0x06, 0x07
# opcode, record length; channel_id, sequence, log_time, publish_time: the 31 bytes before a message's data
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")
_MESSAGE_FIELDS = 2 + 4 + 8 + 8
# opcode, record length; start and end time, uncompressed size and CRC, compression's length and name, records' length
_CHUNK_HEAD = struct.Struct("<BQQQQII4sQ")
COMPRESSION = "zstd"
_CHUNK_FIELDS = _CHUNK_HEAD.size - 9  # (the content before the records: 8 + 8 + 8 + 4 + 4 + 4 + 8)
_INDEX_HEAD = struct.Struct("<BQHI")  # opcode, record length; channel_id, the array's byte length
ZSTD_LEVEL = 3  # zstandard.compress's default, the level mcap's Writer compresses at


class McapWriter:
    """An MCAP file of zstd chunks, with mcap Writer's calls: ``start``, ``register_schema``,
    ``register_channel``, ``add_metadata``, ``add_message``, ``flush`` (closes the chunk, flushes the
    file) and ``finish`` (the summary and the footer; the file stays open).

    ``file`` must be open for reading too (the chunk indexes are read back from it at close); on a file
    that is not a regular one (a device) they are kept in memory instead, as mcap's Writer keeps them.
    """

    def __init__(self, file: BinaryIO, chunk_size: int = 1024 * 1024):
        self._file = file
        self._chunk_size = chunk_size
        self._zstd = zstandard.ZstdCompressor(level=ZSTD_LEVEL)
        self._records = bytearray()  # the chunk being built: its uncompressed records
        # per channel with a message in the chunk (in the order they first came): its log times and offsets,
        # [t, offset, t, offset, ...], the Message Index's array as it is written
        self._indexes: dict[int, list[int]] = {}
        self._schemas: list[Schema] = []
        self._channels: list[Channel] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._channel_counts: dict[int, int] = {}  # the Statistics' channel_message_counts, in mcap Writer's order
        self._messages = 0
        self._start_time = self._end_time = 0
        on_disk = stat.S_ISREG(os.fstat(file.fileno()).st_mode)
        self._at = file.tell() if file.seekable() else 0  # where the next record goes: the offsets of the indexes
        self._chunk_indexes: ChunkIndexesOnDisk | list[ChunkIndex] = ChunkIndexesOnDisk(file) if on_disk else []

    def start(self, profile: str = "", library: str = "") -> None:
        builder = RecordBuilder()
        Header(profile, library).write(builder)
        self._write(MCAP0_MAGIC + builder.end())

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        schema = Schema(id=len(self._schemas) + 1, name=name, encoding=encoding, data=data)
        self._schemas.append(schema)
        self._records += _record(schema)  # into the chunk, ahead of its messages (as mcap's Writer does)
        return schema.id

    def register_channel(self, topic: str, message_encoding: str, schema_id: int) -> int:
        channel = Channel(id=len(self._channels) + 1, topic=topic, message_encoding=message_encoding,
                          schema_id=schema_id, metadata={})
        self._channels.append(channel)
        self._records += _record(channel)
        return channel.id

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """A Metadata record into the data section at once (not into a chunk), its index kept for the summary."""
        record = _record(Metadata(name=name, metadata=data))
        self._metadata_indexes.append(MetadataIndex(offset=self._at, length=len(record), name=name))
        self._write(record)

    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int = 0) -> None:
        """A Message record into the chunk; the chunk is written once it passes ``chunk_size``."""
        records = self._records
        index = self._indexes.get(channel_id)
        if index is None:
            index = self._indexes[channel_id] = []
        index += (log_time, len(records))
        records += _MESSAGE_HEAD.pack(OP_MESSAGE, _MESSAGE_FIELDS + len(data), channel_id, sequence, log_time,
                                      publish_time)
        records += data
        if len(records) > self._chunk_size:
            self._write_chunk()

    def flush(self) -> None:
        """Write the chunk being built (a chunk without a message is not written) and flush the file."""
        if self._indexes:
            self._write_chunk()
        self._file.flush()

    def _write_chunk(self) -> None:
        records, indexes = bytes(self._records), self._indexes
        times = [t for index in indexes.values() for t in index[::2]]
        start, end = min(times), max(times)
        compressed = self._zstd.compress(records)
        parts = [_CHUNK_HEAD.pack(OP_CHUNK, _CHUNK_FIELDS + len(compressed), start, end, len(records),
                                  zlib.crc32(records), len(COMPRESSION), COMPRESSION.encode(), len(compressed)),
                 compressed]
        counts = self._channel_counts
        for channel_id, index in indexes.items():
            parts.append(_INDEX_HEAD.pack(OP_MESSAGE_INDEX, 2 + 4 + 8 * len(index), channel_id, 8 * len(index)))
            parts.append(struct.pack(f"<{len(index)}Q", *index))
            counts[channel_id] = counts.get(channel_id, 0) + len(index) // 2
        offset = self._at
        self._write(b"".join(parts))
        if isinstance(self._chunk_indexes, list):  # (not a regular file: nothing to read back at close)
            self._chunk_indexes.append(self._index_of(parts, offset, start, end, len(records), len(compressed)))
        else:
            self._chunk_indexes.append()
        self._start_time = start if not self._messages else min(start, self._start_time)
        self._end_time = max(end, self._end_time)
        self._messages += len(times)
        self._records, self._indexes = bytearray(), {}

    def _index_of(self, parts: list[bytes], offset: int, start: int, end: int, uncompressed: int,
                  compressed: int) -> ChunkIndex:
        """The Chunk Index of the chunk just written at ``offset`` (its parts: the chunk, then index head, array...)."""
        chunk_length = len(parts[0]) + len(parts[1])
        index = ChunkIndex(message_start_time=start, message_end_time=end, chunk_start_offset=offset,
                           chunk_length=chunk_length, message_index_offsets={}, message_index_length=0,
                           compression=COMPRESSION, compressed_size=compressed, uncompressed_size=uncompressed)
        at = offset + chunk_length
        for channel_id, head, array in zip(self._indexes, parts[2::2], parts[3::2]):
            index.message_index_offsets[channel_id] = at
            at += len(head) + len(array)
        index.message_index_length = at - offset - chunk_length
        return index

    def finish(self) -> None:
        """Write the open chunk, the Data End, the summary and the footer, as mcap's Writer ``finish`` does."""
        if self._indexes:
            self._write_chunk()
        self._write(_record(DataEnd(0)))  # (0: no CRC of the data section, as mcap's Writer by default)
        summary_start = self._at
        builder, offsets = RecordBuilder(), []
        statistics = Statistics(message_count=self._messages, schema_count=len(self._schemas),
                                channel_count=len(self._channels), attachment_count=0,
                                metadata_count=len(self._metadata_indexes), chunk_count=len(self._chunk_indexes),
                                message_start_time=self._start_time, message_end_time=self._end_time,
                                channel_message_counts=self._channel_counts)
        groups: tuple[tuple[Opcode, Iterable[McapRecord]], ...] = (
            (Opcode.SCHEMA, self._schemas), (Opcode.CHANNEL, self._channels), (Opcode.STATISTICS, [statistics]),
            (Opcode.CHUNK_INDEX, self._chunk_indexes), (Opcode.ATTACHMENT_INDEX, []),
            (Opcode.METADATA_INDEX, self._metadata_indexes))
        for opcode, records in groups:
            group_start = builder.count
            for record in records:
                record.write(builder)
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + group_start,
                                         group_length=builder.count - group_start))
        summary_offset_start = summary_start + builder.count
        for offset in offsets:
            offset.write(builder)
        summary = builder.end()
        # the footer's CRC: the summary and the footer's own fields before it (mcap.dev/spec, "Footer (op=0x02)")
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 8 + 8 + 4, summary_start, summary_offset_start),
                         zlib.crc32(summary))
        self._write(summary + _record(Footer(summary_start=summary_start, summary_offset_start=summary_offset_start,
                                             summary_crc=crc)) + MCAP0_MAGIC)

    def _write(self, data: bytes) -> None:
        self._file.write(data)
        self._at += len(data)


def _record(record) -> bytes:
    builder = RecordBuilder()
    record.write(builder)
    return builder.end()
