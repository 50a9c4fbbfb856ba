"""Rewrite a log file with large chunks and a summary: compaction of closed files, repair of killed ones.

While a file is being written each cycle is its own chunk (one zstd frame),
which is what bounds a crash to one cycle but compresses each cycle alone.
Once the recorder has closed a file, nothing can be lost from it by a crash
any more, so it is rewritten with 1 MiB chunks, where zstd sees many cycles
at once. The rewrite goes to a temporary file that replaces the original
atomically (os.replace): a crash during it leaves the original as it was.

A file without its footer (a killed writer, or one abandoned after a write
error) has no summary section, and an indexed reader refuses it: Foxglove's
and Lichtblick's McapIndexedReader.Initialize needs the footer's
summary_start and chunk indexes (lichtblick packages/suite-base/src/players/
IterablePlayer/Mcap/McapIterableSource.ts, tryCreateIndexedReader), and the
MCAP specification asks for a Chunk Index per chunk and the Schema and
Channel records in the summary (website/docs/spec/index.md, "Chunk Index").
``repair`` rewrites such a file from every chunk that reads whole (qtsd.recording.logfile)
through the mcap Writer, which writes that summary and the Statistics
record, and records what was lost in a ``qtsd.repair`` metadata record so
that readers still say so. The next ``qtsd run`` on the same log directory
repairs what a killed daemon left; ``qtsd repair`` does it for any file. A
headless file (killed before its first cycle, qtsd.recording.logfile) has
nothing to keep: repair removes it.

Every file here is rewritten or removed only under its lock
(qtsd.recording.writer.open_held): a file a recorder still writes is refused,
and the temporary stays held until it is renamed into place, so that
retention tells a running compaction's temporary from a killed one's.

Run as ``python -m qtsd.recording.compaction [--repair] FILE...`` by RotatingRecorder, in
its own process at low priority so the control loop never waits for it.
"""

from __future__ import annotations

import fcntl
import json
import os
import sys
from contextlib import contextmanager
from pathlib import Path
from typing import BinaryIO

import mcap.writer as mcap_writer
from mcap.writer import CompressionType, Writer

from qtsd import __version__
from qtsd.errors import QtsdError
from qtsd.recording.logfile import MAGIC, WalkedFile, walk
from qtsd.recording.writer import BUSY, REPAIR_METADATA, open_held, sync_directory

COMPACT_CHUNK_BYTES = 1024 * 1024
# zstd's level for a closed file: 19 leaves about 3/4 of level 3's bytes (what mcap's Writer uses, through
# zstandard.compress's default) on qtsd's cycles, for about 1.5 s of CPU a MiB in a niced child process.
# Any level reads back the same (RFC 8878: the level is the encoder's choice, not part of the frame format).
COMPACT_ZSTD_LEVEL = 19
TMP_SUFFIX = ".compacting"


@contextmanager
def _zstd_level(level: int):
    """mcap's Writer (1.x) compresses a chunk with ``zstandard.compress(data)`` and takes no level: for the
    rewrite only, the module it calls is given one that compresses at ``level``."""
    real = mcap_writer.zstandard

    class AtLevel:
        """zstandard's compress() as mcap calls it, at the given level."""

        @staticmethod
        def compress(data: bytes) -> bytes:
            return real.compress(data, level)
    mcap_writer.zstandard = AtLevel
    try:
        yield
    finally:
        mcap_writer.zstandard = real


def _write(walked: WalkedFile, out: BinaryIO, repair_note: dict[str, str] | None) -> None:
    with _zstd_level(COMPACT_ZSTD_LEVEL):
        _write_chunks(walked, out, repair_note)


def _write_chunks(walked: WalkedFile, out: BinaryIO, repair_note: dict[str, str] | None) -> None:
    w = Writer(out, compression=CompressionType.ZSTD, chunk_size=COMPACT_CHUNK_BYTES)
    w.start(profile="", library=f"qtsd {__version__}")
    schema_ids = {sid: w.register_schema(name=name, encoding=enc, data=data)
                  for sid, (name, enc, data) in sorted(walked.schemas.items())}
    channel_ids = {cid: w.register_channel(topic=topic, message_encoding=enc,
                                           schema_id=schema_ids.get(sid, 0), metadata=meta)
                   for cid, (topic, enc, sid, meta) in sorted(walked.channels.items())}
    for name, values in walked.metadata:
        if name != REPAIR_METADATA:
            w.add_metadata(name, values)
    if repair_note:
        w.add_metadata(REPAIR_METADATA, repair_note)
    for m in walked.messages:
        if m.channel_id in channel_ids:
            w.add_message(channel_ids[m.channel_id], log_time=m.log_time, data=m.data,
                          publish_time=m.publish_time, sequence=m.sequence)
    w.finish()
    out.flush()
    os.fsync(out.fileno())


class Held(QtsdError):
    """Another qtsd holds the file: a recorder writing it, or a repair or compaction of it at work."""


@contextmanager
def _held(path: Path):
    """``path`` under an exclusive lock, taken without waiting, while it is rewritten or removed: a
    recorder still writing it would lose what it writes next, and retention must not delete it."""
    for _ in range(3):
        try:
            held = path.open("rb")
        except FileNotFoundError:
            raise QtsdError(f"{path}: no such file") from None
        try:
            fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            held.close()
            raise Held(f"{path}: {BUSY} (repair a copy with -o)") from None
        if _names(path, held):
            break
        held.close()  # replaced as we locked it: lock what is there now
    else:
        raise QtsdError(f"{path}: it keeps being replaced; try again")
    with held:
        yield


def _names(path: Path, stream: BinaryIO) -> bool:
    try:
        return os.stat(path).st_ino == os.fstat(stream.fileno()).st_ino
    except OSError:
        return False


def _replace(walked: WalkedFile, path: Path, note: dict[str, str] | None) -> None:
    """Replace ``path``, which the caller holds, through a temporary file (a crash leaves the original whole).

    The temporary is held (qtsd.recording.writer.open_held) from its creation to the rename that makes
    it the file, so that retention, which deletes the temporaries of killed compactions, leaves this one
    alone.
    """
    tmp = path.with_name(path.name + TMP_SUFFIX)
    try:
        stream = open_held(tmp)
    except BlockingIOError:
        raise QtsdError(f"{path}: another qtsd is rewriting it (its {tmp.name} is held)") from None
    with stream:
        try:
            _write(walked, stream, note)
            os.replace(tmp, path)
            sync_directory(path.parent)  # the rename too survives a power cut (the data were fsynced before it)
        except BaseException:
            if _names(tmp, stream):
                tmp.unlink()
            raise


def compact(path: str | Path) -> bool:
    """Rewrite ``path`` with large chunks; False (file untouched) when it is not whole and closed."""
    path = Path(path)
    with _held(path):
        walked = walk(path)
        if not walked.closed or walked.losses:
            return False
        _replace(walked, path, None)
    return True


def needs_repair(path: Path) -> bool:
    """A file that does not end with the MCAP magic has no footer: its writer did not finish it."""
    try:
        with path.open("rb") as f:
            f.seek(max(0, path.stat().st_size - len(MAGIC)))
            return f.read() != MAGIC
    except OSError:
        return False


def _repair_note(walked: WalkedFile, kind: str, why: str | None) -> dict[str, str]:
    losses = [{"kind": kind if loss.kind == "killed" else loss.kind,
               "why": (why or loss.why) if loss.kind == "killed" else loss.why,
               "after_ns": loss.after_ns, "before_ns": loss.before_ns}
              for loss in walked.losses if loss.kind != "summary"]  # the rewrite fixes a bad index
    return {"losses": json.dumps(losses), "repaired_by": f"qtsd {__version__}"}


def repair(path: str | Path, out: str | Path | None = None, kind: str = "killed",
           why: str | None = None) -> WalkedFile | None:
    """Finish ``path`` (into ``out``, or in place): summary and indexes from every chunk that reads.

    None when there is nothing to repair (a closed file with no loss). A file that its writer
    still holds (an advisory lock, see Recorder) is refused. A headless file (killed before its
    first message: qtsd.recording.logfile) holds nothing to keep: in place, it is removed; no
    ``out`` is written for it.
    """
    path = Path(path)
    if out is not None and not (Path(out).exists() and os.path.samefile(out, path)):
        walked = walk(path)
        if walked.closed and not walked.losses:
            return None
        if not walked.headless:
            with Path(out).open("wb") as stream:
                _write(walked, stream, _repair_note(walked, kind, why))
        return walked
    with _held(path):
        walked = walk(path)
        if walked.closed and not walked.losses:
            return None
        if walked.headless:
            path.unlink()  # under its lock: no writer has it
        else:
            _replace(walked, path, _repair_note(walked, kind, why))
    return walked


def main(argv: list[str]) -> int:
    try:
        os.nice(10)  # after the control loop, always
    except OSError:
        pass
    fix = argv[:1] == ["--repair"]
    kind, why, names = "killed", None, argv[1:] if fix else argv
    if fix and names[:1] == ["--write-error"]:  # the recorder abandoned these after a write error
        kind, why, names = "write_error", names[1], names[2:]
    status = 0
    for name in names:
        try:
            walked = repair(name, kind=kind, why=why) if fix else compact(name)
            if fix and walked is not None and walked.headless:  # the next run's start cleans up after a kill
                print(f"note: qtsd repair: {name}: removed, {walked.losses[0].why}", file=sys.stderr)
        except Held:  # a recorder writes it, or the repair a start before this one began is at it
            print(f"note: qtsd {'repair' if fix else 'compaction'}: {name}: left alone, another qtsd holds it",
                  file=sys.stderr)
        except Exception as e:  # noqa: BLE001 - a file that cannot be rewritten stays as it was
            if not os.path.lexists(name):
                continue  # retention deleted it since the recorder asked: nothing left to rewrite
            print(f"qtsd compact: {name}: {e}", file=sys.stderr)
            status = 1
    return status


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
