"""docs/log.md, "Crash-bounded": with `recorder.fsync` (the default) every committed cycle has been handed to the
storage device before the next cycle begins.

A power cut cannot be made here (a SIGKILL leaves the page cache, which a power cut does not), so what is
tested is the guarantee a power cut is bounded by. POSIX.1-2017, fsync(): it "shall request that all data
for the open file descriptor named by fildes is to be transferred to the storage device associated with
the file", and "shall not return until the system has completed that action or until an error is
detected". So the bytes a file held at the return of its last fsync are the least a power cut leaves of
it. Linux's fsync(2) adds that this "does not necessarily ensure that the entry in the directory
containing the file has also reached disk; for that an explicit fsync() on a file descriptor for the
directory is also needed": the recorder fsyncs the run's directory once it has made each new file, before
the file's first commit (and the log directory once it has made the run's), and compaction fsyncs the
directory after the rename that replaces a file.

The test runs the daemon's cycle (qtsd.runtime.runner, committing every cycle as qtsd.service.daemon
has it) on the simulated plant and a virtual clock, recording with the daemon's RotatingRecorder into a
real directory, files rotated every 10 cycles. os.fsync is wrapped: after the real call it copies the
file's bytes as they stand (its size at that moment). After each cycle, before the next begins, those
copies of the run's files, read as killed files are read (qtsd.recording.reader), must hold every cycle
so far, in order. With fsync off the same run fsyncs no log file at all, so the check can fail.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

from drivers import make_driver
from qtsd.config import parse_config
from qtsd.errors import QtsdError
from qtsd.control import build_controller
from qtsd.recording.reader import read_run
from qtsd.recording.rotation import RotatingRecorder
from qtsd.runtime.clock import VirtualClock
from qtsd.runtime.metadata import run_metadata
from qtsd.runtime.runner import dry_runner
from qtsd.scenario import parse_scenario

PERIOD_S = 4.0
CYCLES = 30
FILE_S = 40.0  # a file every 10 cycles: the run crosses two rotations
order: list[str] = []  # every path fsynced, in order (a directory by its own path)


def cycles_in(path: Path) -> list[float]:
    """The cycles' t_s in a file read as a killed file is read; a file with its header only holds none yet."""
    try:
        return [c["t_s"] for c in read_run(path).cycles]
    except QtsdError as e:
        if "holds no cycles" in str(e):
            return []
        raise


def _run(tmp_path: Path, fsync: bool, monkeypatch) -> tuple[list[float], list[float], dict[str, bytes], list[Path]]:
    """The cycles run, those after which the fsync'd bytes of the files did not hold every cycle so far, the
    fsync'd bytes of each file (at its last fsync), and the files."""
    config = parse_config({"recorder": {"directory": str(tmp_path / "logs"), "rotate_interval_s": FILE_S,
                                        "compact": False, "fsync": fsync}})
    synced: dict[str, bytes] = {}
    order.clear()
    real_fsync = os.fsync

    def fsync_and_copy(fd: int) -> None:
        real_fsync(fd)
        path = os.readlink(f"/proc/self/fd/{fd}")
        order.append(path)
        if os.path.isdir(path):
            synced[path] = b"a directory"
            return
        size = os.fstat(fd).st_size
        with open(path, "rb") as f:
            synced[path] = f.read(size)

    monkeypatch.setattr(os, "fsync", fsync_and_copy)
    scenario = parse_scenario({"duration_s": CYCLES * PERIOD_S})
    clock = VirtualClock(PERIOD_S)
    driver = make_driver(config, scenario, clock, kind="sim")
    recorder = RotatingRecorder(tmp_path / "logs", config.recorder, time.time_ns(),
                                run_metadata(config, "mpc", scenario=scenario))
    ran: list[float] = []
    unsynced: list[float] = []
    copy = tmp_path / "what-fsync-had-written.mcap"

    def before_the_next_cycle(runner, t_s, record, truth):  # a runner's observer: after the commit
        ran.append(t_s)
        on_device = []  # the cycles in what each file held at its last fsync, in file order
        for f in recorder.files:
            data = synced.get(str(f))
            if data:
                copy.write_bytes(data)
                on_device += cycles_in(copy)
        if on_device != ran:
            unsynced.append(t_s)

    driver.open()
    try:
        runner = dry_runner(config, driver, build_controller(config, "mpc"), clock, recorder, scenario,
                            observers=(before_the_next_cycle,), setpoint_m=(0.0935, 0.0675))
        runner.commit_every = 1  # the daemon's (qtsd.service.daemon), where a dry run commits every 75
        runner.run(CYCLES)
    finally:
        driver.close()
        recorder.close()
    return ran, unsynced, synced, list(recorder.files)


def test_with_fsync_each_cycle_is_on_the_storage_device_before_the_next_begins(tmp_path, monkeypatch):
    ran, unsynced, synced, files = _run(tmp_path, True, monkeypatch)
    assert len(ran) == CYCLES and len(files) >= 3  # the run crossed its rotations
    assert unsynced == []
    # each closed file's last fsync holds the whole file, footer and all: what its cycles were in full
    for f in files:
        assert synced[str(f)] == f.read_bytes()
    assert sum(len(read_run(f).cycles) for f in files) == CYCLES
    # docs/log.md: the directory is fsynced once each new file is made, before that file's first commit, so a
    # file that holds committed cycles has its name on the device too
    # (the files are in the run's own directory, which is new in the log directory: that one once, first)
    logs, run_directory = str(tmp_path / "logs"), str(files[0].parent)
    for f in files:
        first_commit = order.index(str(f))
        assert order[first_commit - 1] == run_directory, order[:first_commit]
    assert order.count(run_directory) == len(files)
    assert order.count(logs) == 1 and order.index(logs) < order.index(run_directory)


def test_compaction_fsyncs_the_directory_after_it_replaces_a_file(tmp_path, monkeypatch):
    """docs/log.md: compaction writes the rewritten file, fsyncs it, renames it over the old one and then fsyncs
    the directory: a power cut after compaction leaves the new file under the old name, not neither."""
    from qtsd.recording.compaction import TMP_SUFFIX, compact
    from qtsd.sim.dry_run import run_scenario

    log = tmp_path / "logs" / "run.mcap"
    log.parent.mkdir()
    run_scenario(parse_scenario({"duration_s": 40.0}), parse_config({}), log_path=log)
    real_fsync, seen = os.fsync, []

    def fsync_and_note(fd: int) -> None:
        real_fsync(fd)
        seen.append((os.readlink(f"/proc/self/fd/{fd}"), os.fstat(fd).st_ino))

    monkeypatch.setattr(os, "fsync", fsync_and_note)
    assert compact(log)
    # the rewritten file's data first (under its temporary name), then the directory, once the rename was made
    assert [p for p, _ in seen] == [str(log) + TMP_SUFFIX, str(log.parent)], seen
    assert seen[0][1] == log.stat().st_ino  # the file fsynced under its temporary name is the one now named


def test_without_fsync_no_log_file_is_fsynced(tmp_path, monkeypatch):
    ran, unsynced, synced, files = _run(tmp_path, False, monkeypatch)
    assert unsynced == ran and len(ran) == CYCLES
    assert not any(path in synced for path in map(str, files))
    assert not any(os.path.isdir(path) for path in synced)  # nor a directory
