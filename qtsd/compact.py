"""Rewrite a closed log file with large chunks: half the size, same messages.

While a file is being written each cycle is its own chunk (one zstd frame),
which is what bounds a crash to one cycle but compresses each cycle alone.
Once the recorder has closed a file, nothing can be lost from it by a crash
any more, so it is rewritten with 1 MiB chunks, where zstd sees many cycles
at once. The rewrite goes to a temporary file that replaces the original
atomically (os.replace): a crash during it leaves the original as it was.
A file without its footer (abandoned after a write error) is left alone,
so that the reader still reports it as truncated.

Run as ``python -m qtsd.compact FILE`` by RotatingRecorder, in its own
process at low priority so the control loop never waits for it.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

from mcap.records import Channel, Footer, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from . import __version__

COMPACT_CHUNK_BYTES = 1024 * 1024
TMP_SUFFIX = ".compacting"


def compact(path: str | Path) -> bool:
    """Rewrite ``path`` with large chunks; False (file untouched) when it has no footer."""
    path = Path(path)
    records = []
    with path.open("rb") as f:
        try:
            for record in StreamReader(f).records:
                records.append(record)
        except Exception:  # noqa: BLE001 - a torn tail: the file was not closed, leave it be
            return False
    if not any(isinstance(r, Footer) for r in records):
        return False
    tmp = path.with_name(path.name + TMP_SUFFIX)
    try:
        with tmp.open("wb") as out:
            w = Writer(out, compression=CompressionType.ZSTD, chunk_size=COMPACT_CHUNK_BYTES)
            w.start(profile="", library=f"qtsd {__version__}")
            schema_ids: dict[int, int] = {}
            channel_ids: dict[int, int] = {}
            for r in records:
                if isinstance(r, Schema) and r.id not in schema_ids:
                    schema_ids[r.id] = w.register_schema(name=r.name, encoding=r.encoding, data=r.data)
                elif isinstance(r, Channel) and r.id not in channel_ids:
                    channel_ids[r.id] = w.register_channel(topic=r.topic, message_encoding=r.message_encoding,
                                                           schema_id=schema_ids.get(r.schema_id, 0),
                                                           metadata=r.metadata)
                elif isinstance(r, Metadata):
                    w.add_metadata(r.name, r.metadata)
                elif isinstance(r, Message):
                    w.add_message(channel_ids[r.channel_id], log_time=r.log_time, data=r.data,
                                  publish_time=r.publish_time, sequence=r.sequence)
            w.finish()
            out.flush()
            os.fsync(out.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return True


def main(argv: list[str]) -> int:
    try:
        os.nice(10)  # after the control loop, always
    except OSError:
        pass
    status = 0
    for name in argv:
        try:
            compact(name)
        except Exception as e:  # noqa: BLE001 - a file that cannot be compacted stays as it was
            print(f"qtsd compact: {name}: {e}", file=sys.stderr)
            status = 1
    return status


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
