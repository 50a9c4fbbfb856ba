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
repairs what a killed daemon left; ``qtsd repair`` does it for any file.

Run as ``python -m qtsd.recording.compaction [--repair] FILE...`` by RotatingRecorder, in
its own process at low priority so the control loop never waits for it.
"""

from __future__ import annotations

import fcntl
import json
import os
import sys
from pathlib import Path

from mcap.writer import CompressionType, Writer

from qtsd import __version__
from qtsd.errors import QtsdError
from qtsd.recording.logfile import MAGIC, WalkedFile, walk
from qtsd.recording.writer import REPAIR_METADATA

COMPACT_CHUNK_BYTES = 1024 * 1024
TMP_SUFFIX = ".compacting"


def _write(walked: WalkedFile, out_path: Path, repair_note: dict[str, str] | None) -> None:
    with out_path.open("wb") as out:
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


def _replace(walked: WalkedFile, path: Path, out: Path | None, note: dict[str, str] | None) -> None:
    """Write ``out``, or replace ``path`` through a temporary file (a crash leaves the original whole)."""
    if out is not None and not (out.exists() and os.path.samefile(out, path)):
        _write(walked, out, note)
        return
    tmp = path.with_name(path.name + TMP_SUFFIX)
    try:
        _write(walked, tmp, note)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def compact(path: str | Path) -> bool:
    """Rewrite ``path`` with large chunks; False (file untouched) when it is not whole and closed."""
    path = Path(path)
    walked = walk(path)
    if not walked.closed or walked.losses:
        return False
    _replace(walked, path, None, None)
    return True


def needs_repair(path: Path) -> bool:
    """A file that does not end with the MCAP magic has no footer: its writer did not finish it."""
    try:
        with path.open("rb") as f:
            f.seek(max(0, path.stat().st_size - len(MAGIC)))
            return f.read() != MAGIC
    except OSError:
        return False


def repair(path: str | Path, out: str | Path | None = None, kind: str = "killed",
           why: str | None = None) -> WalkedFile | None:
    """Finish ``path`` (into ``out``, or in place): summary and indexes from every chunk that reads.

    None when there is nothing to repair (a closed file with no loss). A file that its writer
    still holds (an advisory lock, see Recorder) is refused.
    """
    path = Path(path)
    walked = walk(path)
    if walked.closed and not walked.losses:
        return None
    in_place = out is None or (Path(out).exists() and os.path.samefile(out, path))
    with path.open("rb") as held:
        try:
            if in_place:  # replacing a file its recorder still writes would lose what it writes next
                fcntl.flock(held, fcntl.LOCK_SH | fcntl.LOCK_NB)
        except BlockingIOError:
            raise QtsdError(f"{path}: a recorder is still writing it (repair a copy with -o)") from None
        losses = [{"kind": kind if loss.kind == "killed" else loss.kind,
                   "why": (why or loss.why) if loss.kind == "killed" else loss.why,
                   "after_ns": loss.after_ns, "before_ns": loss.before_ns}
                  for loss in walked.losses if loss.kind != "summary"]  # the rewrite fixes a bad index
        note = {"losses": json.dumps(losses), "repaired_by": f"qtsd {__version__}"}
        _replace(walked, path, Path(out) if out is not None else None, note)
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
            repair(name, kind=kind, why=why) if fix else compact(name)
        except Exception as e:  # noqa: BLE001 - a file that cannot be rewritten stays as it was
            print(f"qtsd compact: {name}: {e}", file=sys.stderr)
            status = 1
    return status


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
