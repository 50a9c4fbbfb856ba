"""The recorder's MCAP writer writes, for the same calls, byte for byte what mcap's own Writer (1.x) writes.

qtsd.recording.mcap_writer packs the Message, Chunk and Message Index records itself, from the MCAP
specification (mcap.dev/spec; github:foxglove/mcap, docs/specification/README.md: "Message (op=0x05)",
"Chunk (op=0x06)", "Message Index (op=0x07)"). The reference for the bytes is the real mcap Writer given the
same calls, and the reference reader is mcap's, with its CRC checks on; Lichtblick's rules for the
log are tests/recording/test_foxglove_viewer_rules.py's, on the recorder's files.
"""

from __future__ import annotations

import os
import threading

import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from qtsd.recording.mcap_writer import McapWriter

T0 = 1_800_000_000_000_000_000


def _calls(w, chunks: int) -> None:
    """Three channels on two schemas, two metadata records, and ``chunks`` flushes of zero to three messages
    each, some on two channels, log times out of order within a chunk, one large message."""
    w.start(profile="", library="test")
    a = w.register_schema(name="a", encoding="jsonschema", data=b'{"type": "object"}')
    b = w.register_schema(name="b", encoding="jsonschema", data=b'{"type": "object", "title": "b"}')
    channels = [w.register_channel(topic=f"/t{k}", message_encoding="json", schema_id=(a, b, a)[k]) for k in range(3)]
    w.add_metadata("qtsd", {"log_format": "2", "version": "x"})
    w.add_metadata("qtsd.file", {})
    for k in range(chunks):
        for j in range(k % 4):  # (k % 4 == 0: a flush with no message, which writes no chunk)
            size = 3000 if k == 7 else 1
            w.add_message(channels[(k + j) % 3], log_time=T0 + k * 4 * 10**9 - j * 1000, publish_time=T0 + k,
                          sequence=k * 3 + j, data=b'{"t_s": %d, "x": "%s"}' % (k, b"y" * size))
        w.flush()  # a chunk per cycle, as Recorder.commit closes it
    w.add_message(channels[2], log_time=T0 + 1, publish_time=T0 + 1, sequence=2**32 - 1, data=b"{}")
    w.finish()  # with a chunk still open


def _mcap(path, chunks: int, chunk_size: int) -> bytes:
    with path.open("wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD, chunk_size=chunk_size)
        _calls(w, chunks)
    return path.read_bytes()


def _ours(path, chunks: int, chunk_size: int) -> bytes:
    with path.open("w+b") as f:  # (read back at close: the chunk indexes)
        _calls(McapWriter(f, chunk_size=chunk_size), chunks)
    return path.read_bytes()


@pytest.mark.parametrize("chunk_size", [1024 * 1024, 200])  # 200 B: chunks also closed as they pass the size
def test_the_file_is_byte_for_byte_what_mcaps_writer_writes(tmp_path, chunk_size):
    ours = _ours(tmp_path / "ours.mcap", 300, chunk_size)
    assert ours == _mcap(tmp_path / "mcap.mcap", 300, chunk_size)
    with (tmp_path / "ours.mcap").open("rb") as f:  # and mcap's reader reads every message through its index
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        messages = list(reader.iter_messages(log_time_order=False))
    expected = sum(k % 4 for k in range(300)) + 1
    assert summary.statistics.message_count == len(messages) == expected
    assert len(summary.chunk_indexes) == summary.statistics.chunk_count
    assert {c.topic for c in summary.channels.values()} == {"/t0", "/t1", "/t2"}
    assert messages[-1][2].sequence == 2**32 - 1 and messages[0][2].data == b'{"t_s": 1, "x": "y"}'


def test_a_file_without_messages_is_mcaps_too(tmp_path):
    assert _ours(tmp_path / "ours.mcap", 1, 1024) == _mcap(tmp_path / "mcap.mcap", 1, 1024)


def test_on_a_pipe_the_chunk_indexes_kept_in_memory_are_mcaps(tmp_path):
    """A file that reads nothing back (a pipe, a device) keeps its chunk indexes in memory; the summary is the same."""
    read, write = os.pipe()
    got = bytearray()

    def drain():
        with os.fdopen(read, "rb") as r:
            while data := r.read(65536):
                got.extend(data)

    drainer = threading.Thread(target=drain)
    drainer.start()
    with os.fdopen(write, "wb") as f:
        _calls(McapWriter(f, chunk_size=200), 60)
    drainer.join(10)
    assert bytes(got) == _mcap(tmp_path / "mcap.mcap", 60, 200)
