"""The daemon's recorder: rotated MCAP files, retention, and a full disk that never stops control.

Layout: ``DIRECTORY/run-<run start>/qtsd-<file start>-<part>.mcap``, times
in UTC (``20261213T181500.000Z``), so that name order is time order. A
file that has been closed is compacted (qtsd.recording.compaction) in a child process. Every file
repeats the run's metadata and carries ``qtsd.file`` (run start, part
number); qtsd.recording.reader reads a run's directory back as one run.

A write error (a full disk, a removed directory, EFBIG) is caught here and
never reaches the control loop: the file in use is abandoned (what was
committed stays readable), messages are dropped while ``fault`` says why,
and every ``RETRY_S`` of run time a new file is tried, after retention has
had a chance to free space. The daemon turns ``fault`` into an alarm. Once a
new file is open, the abandoned one is repaired (qtsd.recording.compaction: summary and
index, and a note that a write error ended it) in a child process.

A file whose path no longer leads to it (its directory was deleted or moved)
is found after the commit of the cycle that noticed it: ``fault`` says so for
that cycle, with how many cycles the lost file held, and recording goes on
in a new file in a recreated directory.

Files a killed daemon left without footer in the same log directory are
repaired the same way when the next run starts, and those it left before
their first cycle (a kill as it opened a file) are removed. Every file is
written under its lock (qtsd.recording.writer.open_held), and retention
deletes only what no writer holds: a running compaction's temporary stays.

`qtsd run --log FILE` records in one file instead (``SingleFileRecorder``), with the same promise.
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from datetime import datetime, timezone
from pathlib import Path

from qtsd.recording.compaction import TMP_SUFFIX, needs_repair
from qtsd.config import RecorderSection
from qtsd.recording.writer import Recorder, remove_if_abandoned, sync_directory

RETRY_S = 10.0  # after a write error, how long (run time) before a new file is tried
COMPACT_WAIT_S = 30.0  # close() waits this long for the compaction of the last files
_PACKAGE_ROOT = str(Path(__file__).resolve().parents[2])


def utc_stamp(epoch_ns: int) -> str:
    """A sortable UTC file-name stamp, e.g. 20261213T181500.123Z."""
    t = datetime.fromtimestamp(epoch_ns / 1e9, tz=timezone.utc)
    return t.strftime("%Y%m%dT%H%M%S.") + f"{t.microsecond // 1000:03d}Z"


def _error_text(e: OSError) -> str:
    return f"{e.filename + ': ' if e.filename else ''}{e.strerror or e}"


def apply_retention(directory: Path, retain_age_s: float, budget_bytes: int, now_s: float,
                    keep: Path | None = None) -> list[Path]:
    """Delete log files older than retain_age_s, then the oldest while they total over budget_bytes.

    ``keep`` (the file being written) is never deleted, nor is any file a writer holds (a recorder,
    a repair, a compaction: qtsd.recording.writer.open_held): only a killed compaction's temporary
    goes, not a running one's. Returns what was deleted.
    """
    for temporary in directory.glob(f"run-*/*{TMP_SUFFIX}"):
        remove_if_abandoned(temporary)
    files = sorted(directory.glob("run-*/qtsd-*.mcap"))  # names are UTC times: oldest first
    sizes = {}
    for f in files:
        try:
            st = f.stat()
        except OSError:
            continue
        sizes[f] = (st.st_size, st.st_mtime)
    deleted = []

    def delete(f: Path) -> bool:
        if f == keep or not remove_if_abandoned(f):
            return False
        deleted.append(f)
        try:
            if not any(f.parent.iterdir()):
                f.parent.rmdir()
        except OSError:
            pass  # retention is best effort; the next rotation tries again
        return True

    for f, (_, mtime) in sizes.items():
        if now_s - mtime > retain_age_s:
            delete(f)
    total = sum(size for f, (size, _) in sizes.items() if f not in deleted)
    for f, (size, _) in sizes.items():
        if total <= budget_bytes:
            break
        if f not in deleted and delete(f):
            total -= size
    return deleted


class RotatingRecorder:
    """Same API as Recorder (write, event, commit, close) plus ``fault``; never raises OSError."""

    def __init__(self, directory: str | Path, config: RecorderSection, start_epoch_ns: int,
                 metadata: dict[str, str], wall_clock_s=time.time):
        self.directory = Path(directory)
        self.config = config
        self._start_ns = start_epoch_ns
        self._metadata = metadata
        self._wall_clock_s = wall_clock_s
        self.run_directory = self.directory / f"run-{utc_stamp(start_epoch_ns)}"
        self.files: list[Path] = []
        self.fault: str | None = None  # None when recording works
        self.dropped_messages = 0  # since the fault started
        self._recorder: Recorder | None = None
        self._file_start_s = 0.0
        self._last_t_s = 0.0
        self._retry_at_s = 0.0
        self._resumed_after: str | None = None
        self._compactions: list[subprocess.Popen] = []  # compactions and repairs in child processes
        self._cycles_in_file = 0
        self._abandoned: list[tuple[Path, str]] = []  # files left after a write error, and why
        self._fault_for_one_cycle = False
        self.left_behind = self._repair_left_behind()
        self._open(0.0)

    def _repair_left_behind(self) -> list[Path]:
        """Files of earlier runs here without their footer (a killed daemon): repaired in a child."""
        try:
            files = [f for f in sorted(self.directory.glob("run-*/qtsd-*.mcap")) if needs_repair(f)]
        except OSError:
            return []
        if files:
            self._child(["--repair", *map(str, files)])
        return files

    # -- files -------------------------------------------------------------
    def _open(self, t_s: float) -> None:
        # room for the file about to be written, so that all files together keep to the budget
        apply_retention(self.directory, self.config.retain_age_s,
                        self.config.retain_total_bytes - self.config.rotate_size_bytes, self._wall_clock_s())
        part = len(self.files) + 1
        # start time first (name order = time order), then the part: two files never share a name
        path = self.run_directory / f"qtsd-{utc_stamp(self._start_ns + int(round(t_s * 1e9)))}-{part:04d}.mcap"
        try:
            self.run_directory.mkdir(parents=True, exist_ok=True)
            if self.config.fsync and part == 1:
                sync_directory(self.directory)  # the run's directory, new in it, keeps its name after a power cut
            self._recorder = Recorder(
                path, self._start_ns, self._metadata, fsync=self.config.fsync, detail=self.config.detail,
                file_metadata={"run_start_utc": utc_stamp(self._start_ns), "part": str(part)},
            )
            self._recorder.commit()  # the header and metadata are on disk before the first cycle
        except OSError as e:
            self._recorder = None
            if not isinstance(e, BlockingIOError):  # (that one is another qtsd's file: not ours to delete)
                try:
                    path.unlink()  # an empty or headless file is no use to anyone
                except OSError:
                    pass
            self._failed(t_s, e)
            return
        self.files.append(path)
        self._file_start_s = t_s
        self._cycles_in_file = 0
        if self.fault is not None:
            self._resumed_after = self.fault
            self.fault = None
        for abandoned, why in self._abandoned:  # space again: give those files their summary
            self._child(["--repair", "--write-error", why, str(abandoned)])
        self._abandoned = []

    def _failed(self, t_s: float, e: OSError) -> None:
        where = self.directory
        if self._recorder is not None:
            where = self._recorder.path
            self._recorder.abandon()
            self._recorder = None
        self.fault = f"recording to {where} failed: {_error_text(e)}"
        if where != self.directory:
            self._abandoned.append((where, self.fault))
        self._retry_at_s = t_s + RETRY_S

    def _lost_file(self, t_s: float) -> None:
        """The file was deleted under us: say so this cycle, and go on in a new file right away."""
        lost = self._recorder.path
        self._recorder.abandon()
        self._recorder = None
        self.fault = (f"{lost} was deleted with {self._cycles_in_file} cycles in it (its directory went away?); "
                      "they are lost, recording goes on in a new file")
        self._open(t_s)
        if self._recorder is not None:  # resumed: the alarm still stands for this one cycle
            self.fault = self._resumed_after
            self._fault_for_one_cycle = True

    def _compact(self, path: Path) -> None:
        """Rewrite a closed file with large chunks, in a child process: the loop never waits for it."""
        if self.config.compact:
            self._child([str(path)])

    def _child(self, args: list[str]) -> None:
        """``python -m qtsd.recording.compaction ARGS`` in a child process at low priority."""
        self._compactions = [p for p in self._compactions if p.poll() is None]
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(filter(None, [_PACKAGE_ROOT, env.get("PYTHONPATH")]))
        try:
            self._compactions.append(subprocess.Popen(
                [sys.executable, "-m", "qtsd.recording.compaction", *args], env=env, stdin=subprocess.DEVNULL,
                stdout=subprocess.DEVNULL, close_fds=True))
        except OSError:
            pass  # no compaction: the file is complete and readable as it is, only larger

    def _rotate_due(self, t_s: float) -> bool:
        return (t_s - self._file_start_s >= self.config.rotate_interval_s
                or self._recorder.size_bytes >= self.config.rotate_size_bytes)

    # -- the Recorder API --------------------------------------------------
    def write(self, topic: str, t_s: float, message: dict) -> None:
        self._last_t_s = t_s
        if self._recorder is None:
            self.dropped_messages += 1
            return
        if self._resumed_after is not None:
            note, self._resumed_after = self._resumed_after, None
            self.event(t_s, "recording_resumed",
                       f"{self.dropped_messages} messages lost after: {note}")
            self.dropped_messages = 0
        try:
            self._recorder.write(topic, t_s, message)
        except OSError as e:  # a chunk that filled up was written out and failed
            self.dropped_messages += 1
            self._failed(t_s, e)
        except ValueError as e:  # a number JSON cannot hold (inf, NaN outside the nullable fields)
            if topic != "/qtsd/event":
                self.event(t_s, "recording_error", f"a {topic} message was dropped: {e}")

    def event(self, t_s: float, kind: str, detail: str, data: dict | None = None) -> None:
        self.write("/qtsd/event", t_s, {"t_s": t_s, "kind": kind, "detail": detail, "data": data})

    def commit(self) -> None:
        """The cycle is complete: make it durable; rotate or retry between cycles, never inside one."""
        t_s = self._last_t_s
        if self._recorder is None:
            if t_s >= self._retry_at_s:
                self._open(t_s)
            return
        if self._fault_for_one_cycle:
            self._fault_for_one_cycle = False
            self.fault = None
        try:
            self._recorder.commit()
            self._cycles_in_file += 1
            if self._recorder.unlinked():
                self._lost_file(t_s)
                return
            if self._rotate_due(t_s):
                self._recorder.close()
                self._compact(self._recorder.path)
                self._recorder = None
                self._open(t_s)
        except OSError as e:
            self._failed(t_s, e)

    def close(self, wait_s: float = COMPACT_WAIT_S) -> None:
        """Close the file being written; wait at most ``wait_s`` for compactions still running."""
        if self._recorder is not None:
            try:
                self._recorder.close()
                self._compact(self._recorder.path)
            except OSError as e:
                self._failed(self._last_t_s, e)
            self._recorder = None
        for abandoned, why in self._abandoned:  # stopped while the fault lasted: finish them if there is room
            self._child(["--repair", "--write-error", why, str(abandoned)])
        self._abandoned = []
        deadline = time.monotonic() + wait_s
        for p in self._compactions:
            try:
                p.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass  # it goes on alone; the original stays until it replaces it whole
        self._compactions = []

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


class SingleFileRecorder:
    """The daemon's recorder in one file (`qtsd run --log FILE`), with the rotating recorder's promise: a write
    error sets ``fault`` and stops recording, never raises into the loop."""

    def __init__(self, recorder: Recorder):
        self._recorder: Recorder | None = recorder
        self.fault: str | None = None

    def _guard(self, call, *args) -> None:
        if self._recorder is None:
            return
        try:
            call(*args)
        except OSError as e:
            self.fault = f"{self._recorder.path}: {e.strerror or e}; recording stopped"
            self._recorder.abandon()  # what was committed stays readable
            self._recorder = None

    def write(self, topic: str, t_s: float, message: dict) -> None:
        try:
            self._guard(lambda: self._recorder.write(topic, t_s, message))
        except ValueError as e:  # a number JSON cannot hold: drop that message, say so, keep recording
            if topic != "/qtsd/event":
                self.event(t_s, "recording_error", f"a {topic} message was dropped: {e}")

    def event(self, t_s: float, kind: str, detail: str, data: dict | None = None) -> None:
        self._guard(lambda: self._recorder.event(t_s, kind, detail, data))

    def commit(self) -> None:
        self._guard(lambda: self._recorder.commit())

    def close(self, wait_s: float = 0.0) -> None:
        self._guard(lambda: self._recorder.close())
