"""The recorder's crash windows (issue 20): a file killed as it was made, and a compaction retention deleted.

What a file "cut inside its header" is comes from the MCAP specification
(github:foxglove/mcap, website/docs/spec/index.md; mcap.dev/spec), read here
on its own terms, not through qtsd's walker:
- "Magic": a file begins with the 8 bytes 0x89, M, C, A, P, 0x30, \\r, \\n;
- "Header": the first record after the magic is the Header, ``<0x01><record
  content length><record>``; "Records": the opcode is one byte and the length
  a uint64 (little-endian, "Serialization");
- "Header (op=0x01)": its content is two Strings, profile and library, each a
  uint32 byte length and that many UTF-8 bytes.
A SIGKILL while the recorder opens a file leaves such a file: 0 bytes (the
open before the first write), or its first write cut short. It holds no cycle.
"""

from __future__ import annotations

import filecmp
import os
import random
import re
import shutil
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

from qtsd.errors import QtsdError
from qtsd.recording.compaction import TMP_SUFFIX
from qtsd.recording.reader import describe_losses, read_run
from qtsd.recording.rotation import apply_retention
from qtsd.recording.writer import Recorder

ROOT = Path(__file__).resolve().parents[2]
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}
# SIGKILLs in rotation: HITS stopped in each window of it, and AIMED at random times in it (as the red team did)
HITS = int(os.environ.get("QTSD_TEST_HITS", "3"))
AIMED = int(os.environ.get("QTSD_TEST_AIMED", "6"))
# each window of a rotation, in the order a rotation passes them, and the pause of rotate that stops in it
WINDOWS = {"before the next file": "closed", "as the next file was made": "made", "after": "first"}
MAGIC = bytes([0x89]) + b"MCAP" + bytes([0x30]) + b"\r\n"  # the spec's "Magic", byte by byte
# tests/helpers is on sys.path (pyproject: pythonpath)
from helpers import warm  # noqa: E402
from helpers.recorder_child import (PERIOD_S, RETAIN_BYTES, ROTATE_BYTES, ROTATE_CYCLES, RotationForks,  # noqa: E402
                                    compactions_of, cycle, recorder)


def _header_end(data: bytes) -> int:
    """Where the Header record ends, from the spec's layout; asserts the file follows it."""
    assert data[:8] == MAGIC
    assert data[8] == 0x01, "the first record after the magic is the Header"
    (length,) = struct.unpack_from("<Q", data, 9)
    i = 17
    for _ in ("profile", "library"):
        (n,) = struct.unpack_from("<I", data, i)
        data[i + 4:i + 4 + n].decode("utf-8")
        i += 4 + n
    assert i == 17 + length, "profile and library fill the Header's content"
    return i


def _cli(*args):
    return warm.run([sys.executable, "-m", "qtsd.cli", *map(str, args)], env=ENV, capture_output=True,
                          text=True, timeout=120)


def _notes(text: str) -> list[str]:
    return [line for line in text.splitlines() if line.startswith("note:")]


@pytest.fixture(scope="module")
def clean_run(tmp_path_factory) -> Path:
    """A run of the real control cycle on the simulated plant, rotated into three files and closed."""
    from helpers.recorder_child import sim

    logs = tmp_path_factory.mktemp("clean")
    sim(str(logs), cycles=150)  # files of 200 s: 50 cycles each
    (run_dir,) = logs.glob("run-*")
    assert len(list(run_dir.glob("*.mcap"))) == 3
    return run_dir


def _with_killed_files(clean_run: Path, tmp_path: Path) -> tuple[Path, Path, Path]:
    """A copy of the clean run, with a 0-byte file and a file cut inside its header after its last file."""
    logs = tmp_path / "logs"
    run_dir = logs / clean_run.name
    shutil.copytree(clean_run, run_dir)
    last = sorted(run_dir.glob("*.mcap"))[-1]
    empty = run_dir / last.name.replace("-0003.mcap", "-0099.mcap")
    with open(empty, "w"):  # : > RUN/qtsd-...-0099.mcap
        pass
    data = last.read_bytes()
    cut = run_dir / last.name.replace("-0003.mcap", "-0004.mcap")
    cut.write_bytes(data[:_header_end(data) - 3])  # inside the library string
    return run_dir, empty, cut


@pytest.mark.slow
def test_a_run_with_an_empty_file_and_one_cut_inside_its_header_replays_and_exports_with_one_note_each(
        clean_run, tmp_path):
    run_dir, empty, cut = _with_killed_files(clean_run, tmp_path)
    clean = _cli("replay", clean_run)
    assert clean.returncode == 0 and "reproduced" in clean.stdout, clean.stdout + clean.stderr
    r = _cli("replay", run_dir)
    assert r.returncode == 0 and r.stderr == "", r.stderr
    notes = _notes(r.stdout)
    assert len(notes) == 2 and empty.name in notes[1] and cut.name in notes[0], notes
    assert "0 bytes" in notes[1] and "cut inside its MCAP header" in notes[0] and "no cycles" in notes[0]
    # the replay itself is the clean run's, word for word, but for the directory's name and the speed
    def same(text):
        text = text.replace(str(clean_run), "RUN").replace(str(run_dir), "RUN")
        return re.sub(r"[\d,]+ cycles/s", "N cycles/s", text)
    others = [same(line) for line in r.stdout.splitlines() if not line.startswith("note:")]
    assert others == same(clean.stdout).splitlines()

    out, clean_out = tmp_path / "csv", tmp_path / "clean-csv"
    r = _cli("export", run_dir, "--csv", out)
    assert r.returncode == 0 and r.stderr == "", r.stderr
    assert len(_notes(r.stdout)) == 2
    assert _cli("export", clean_run, "--csv", clean_out).returncode == 0
    for table in clean_out.glob("*.csv"):  # every cycle and event, as the clean run gives them
        assert filecmp.cmp(table, out / table.name, shallow=False), table.name


@pytest.mark.slow
def test_qtsd_repair_removes_a_file_with_no_cycles_with_one_note(clean_run, tmp_path):
    run_dir, empty, cut = _with_killed_files(clean_run, tmp_path)
    for bad in (empty, cut):  # one file at a time, as the issue found it: exit 2 "not an MCAP file"
        r = _cli("repair", bad)
        assert r.returncode == 0 and r.stderr == "", r.stderr
        assert _notes(r.stdout) == [r.stdout.strip()] and str(bad) in r.stdout and r.stdout.strip().endswith(
            "removed"), r.stdout
        assert not bad.exists()
    run_dir, empty, cut = _with_killed_files(clean_run, tmp_path / "again")
    r = _cli("repair", run_dir)  # the directory of the run: each file that needs it
    assert r.returncode == 0 and r.stderr == "", r.stderr
    assert len(_notes(r.stdout)) == 2 and not empty.exists() and not cut.exists()
    for f in clean_run.glob("*.mcap"):  # the closed files are left as they were
        assert filecmp.cmp(f, run_dir / f.name, shallow=False)
    out = tmp_path / "out.mcap"
    (_, empty, _) = _with_killed_files(clean_run, tmp_path / "third")
    r = _cli("repair", empty, "-o", out)  # -o leaves the input alone, and there is nothing to write
    assert r.returncode == 0 and len(_notes(r.stdout)) == 1 and "not written" in r.stdout
    assert empty.exists() and not out.exists()


@pytest.mark.slow
def test_every_cut_before_the_first_cycle_is_a_killed_file_with_no_cycles(clean_run, tmp_path):
    first = sorted(clean_run.glob("*.mcap"))[0]
    data = first.read_bytes()
    header_end = _header_end(data)
    # where the first cycle's chunk begins: after the Header and the Metadata records (spec opcodes 0x01, 0x0C)
    pos = 8
    while data[pos] in (0x01, 0x0C):
        pos += 9 + struct.unpack_from("<Q", data, pos + 1)[0]
    assert data[pos] == 0x06, "the first cycle is a Chunk record"
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    shutil.copy(first, run_dir / first.name)
    whole = read_run(run_dir)
    cut = run_dir / first.name.replace("-0001.mcap", "-0002.mcap")
    sizes = sorted(set(range(0, header_end + 2)) | set(range(header_end, pos + 1 + 200, 37)))
    for n in sizes:  # inside the magic, the Header, the metadata and the first chunk
        cut.write_bytes(data[:n])
        run = read_run(run_dir)
        assert run.cycles == whole.cycles, n
        notes = describe_losses(run)
        assert len(notes) == 1 and cut.name in notes[0] and "no cycles" in notes[0], (n, notes)
        with pytest.raises(QtsdError, match="holds no cycles"):
            read_run(cut)  # alone, there is nothing to read: one line that says why
    # a file of the same length that is not a prefix of MCAP is still no MCAP file
    cut.write_bytes(b"\x89MCAP1\r\n" + data[8:header_end])
    with pytest.raises(QtsdError, match="not an MCAP file"):
        read_run(run_dir)


@pytest.mark.slow
def test_the_next_start_removes_them_without_a_compaction_error(clean_run, tmp_path, capfd):
    run_dir, empty, cut = _with_killed_files(clean_run, tmp_path)
    capfd.readouterr()
    for start in (1, 2):  # every later `qtsd run` on that directory logged a compaction error
        rec = recorder(str(run_dir.parent), start_offset_s=3600 * start)
        rec.write("/qtsd/cycle", 0.0, cycle(0))
        rec.commit()
        rec.close()  # waits for its repair child
        err = capfd.readouterr().err
        assert "qtsd compact:" not in err, err
        if start == 1:
            assert rec.left_behind == [cut, empty]
            lines = err.strip().splitlines()
            assert len(lines) == 2 and all("removed" in line and "no cycles" in line for line in lines), lines
        else:
            assert rec.left_behind == [] and err == ""
    assert not empty.exists() and not cut.exists()
    assert [c["t_s"] for c in read_run(run_dir).cycles] == [c["t_s"] for c in read_run(clean_run).cycles]


def _closed_file(directory: Path, cycles: int) -> Path:
    rec = recorder(str(directory), rotate_interval_s=1e7)
    for k in range(cycles):
        rec.write("/qtsd/cycle", k * PERIOD_S, cycle(k))
        rec.commit()
    rec.close()
    (f,) = directory.glob("run-*/*.mcap")
    return f


def _compaction_at_work(f: Path) -> subprocess.Popen:
    """`python -m qtsd.recording.compaction FILE`, as the recorder starts it, stopped (SIGSTOP) while it
    writes its temporary: whatever the machine's speed, the test acts on a compaction at work.

    A compaction can finish between the look at its temporary and the stop; then the file is put back
    and a new one started, so that no test passes on a compaction that had already ended."""
    original = f.read_bytes()
    tmp = f.with_name(f.name + TMP_SUFFIX)
    for _ in range(20):
        child = subprocess.Popen([sys.executable, "-m", "qtsd.recording.compaction", str(f)], env=ENV,
                                 stderr=subprocess.PIPE, text=True)
        deadline = time.monotonic() + 120
        while not tmp.exists():
            assert child.poll() is None, child.stderr.read()
            assert time.monotonic() < deadline
            time.sleep(0.0005)
        child.send_signal(signal.SIGSTOP)
        while _state(child.pid) not in ("T", "Z"):  # stopped, or it had exited already
            time.sleep(0.0005)
        if _state(child.pid) == "T" and tmp.exists():
            return child
        child.send_signal(signal.SIGCONT)
        assert child.wait(120) == 0, child.stderr.read()
        f.write_bytes(original)
    raise AssertionError("every compaction ended before it could be stopped at work")


def _state(pid: int) -> str:
    """The process's state letter (proc(5), /proc/PID/stat field 3: R, S, D, T stopped, Z zombie...)."""
    stat = Path(f"/proc/{pid}/stat").read_text()
    return stat[stat.rindex(")") + 2]


@pytest.mark.slow
def test_retention_at_a_rotation_leaves_a_running_compaction_alone(tmp_path):
    logs = tmp_path / "logs"
    f = _closed_file(logs, 3000)  # about 1 MB: its compaction writes for a while
    before, size = read_run(f).cycles, f.stat().st_size
    child = _compaction_at_work(f)
    # what the recorder does at each rotation, while the compaction holds its temporary
    apply_retention(logs, 86400.0, 1 << 30, time.time())
    assert f.with_name(f.name + TMP_SUFFIX).exists(), "retention deleted a compaction at work"
    child.send_signal(signal.SIGCONT)
    assert child.wait(120) == 0 and child.stderr.read() == ""  # was: No such file or directory: '...compacting'
    assert f.stat().st_size < size / 2, "left uncompacted"
    assert read_run(f).cycles == before
    with open(f, "rb") as stream:
        assert make_reader(stream).get_summary().chunk_indexes


@pytest.mark.slow
def test_retention_removes_what_a_killed_compaction_left(tmp_path):
    logs = tmp_path / "logs"
    f = _closed_file(logs, 3000)
    original = f.read_bytes()
    child = _compaction_at_work(f)
    child.send_signal(signal.SIGKILL)
    child.wait()
    tmp = f.with_name(f.name + TMP_SUFFIX)
    assert tmp.exists()
    apply_retention(logs, 86400.0, 1 << 30, time.time())
    assert not tmp.exists() and f.read_bytes() == original


@pytest.mark.slow
def test_a_second_writer_is_refused_and_the_log_being_written_stays_whole(tmp_path):
    log = tmp_path / "run.mcap"
    rec = Recorder(log, 1_800_000_000_000_000_000, {"config": "{}"})
    for k in range(5):
        rec.write("/qtsd/cycle", k * PERIOD_S, cycle(k))
        rec.commit()
    r = _cli("sim", "--log", log)  # another qtsd on the same file
    assert r.returncode == 2 and r.stderr.strip().splitlines() == [f"qtsd sim: {log}: another qtsd is writing this log"]
    rec.write("/qtsd/cycle", 5 * PERIOD_S, cycle(5))
    rec.commit()
    rec.close()
    assert [c["t_s"] for c in read_run(log).cycles] == [k * PERIOD_S for k in range(6)]


@pytest.mark.slow
def test_sigkills_in_each_window_of_a_rotation_lose_no_committed_cycle_and_leave_every_file_indexed(
        tmp_path, capfd):
    """The red team's run: SIGKILL while the recorder rotates (closes a file, starts its compaction,
    applies retention, opens the next), in one log directory with a 1 MiB budget. HITS kills stop in each
    window of the rotation (before the next file is made, as it is made, once it has a cycle: a timed kill
    seldom lands in the second, 1 in 50 on a loaded machine), AIMED more land at random times in it."""
    logs = tmp_path / "logs"
    journal = tmp_path / "journal.txt"  # the recorder's stderr, which its compaction children share
    rng = random.Random(20)
    durations = [0.004]  # how long a rotation takes, as the child measures it: where to aim
    plan = [pause for pause in WINDOWS.values() for _ in range(HITS)] + [None] * AIMED
    rng.shuffle(plan)
    landed = dict.fromkeys(WINDOWS, 0)
    with open(journal, "a") as err:
        forks = RotationForks(ENV, err)  # each child a process of its own, without a fresh interpreter's imports
        try:
            for i, pause in enumerate(plan):
                rotations, committed = rng.choice((1, 2)), -1
                pid, out = forks.start(logs, 3600 * i, pause, rotations)
                with out:
                    for line in out:
                        word, k = line.split()[:2]
                        if word == "committed":
                            committed = int(k)
                        elif word == "rotated":
                            durations.append(float(line.split()[2]))
                        elif word == "paused":
                            break
                        elif word == "rotating" and pause is None:
                            rotations -= 1
                            if rotations == 0:
                                time.sleep(rng.uniform(0.0, 1.5 * sorted(durations)[len(durations) // 2]))
                                break
                    os.kill(pid, signal.SIGKILL)
                    forks.reap(pid)
                    for line in out:  # what it printed before it died
                        word, k = line.split()[:2]
                        committed = int(k) if word == "committed" else committed
                        if word == "rotated":
                            durations.append(float(line.split()[2]))
                assert committed > 0, "the child never got going"
                run_dir = sorted(logs.glob("run-*"))[-1]
                run = read_run(run_dir)  # every cycle it committed, in order, and nothing else
                t = [c["t_s"] for c in run.cycles]
                assert t == [k * PERIOD_S for k in range(len(t))] and len(t) in (committed + 1, committed + 2), \
                    (i, committed, t[-3:])
                # where it landed: before the next file was made (the last file closed), as it was made (a file
                # with no cycles), or once the next file had its first cycle
                newest = sorted(run_dir.glob("*.mcap"))[-1]
                if any(s.kind == "headless" for s in run.losses):
                    window = "as the next file was made"
                elif newest.read_bytes().endswith(MAGIC):
                    window = "before the next file"
                else:
                    window = "after"
                assert pause is None or WINDOWS[window] == pause, (i, pause, window)
                landed[window] += 1
        finally:
            forks.close()
    with capfd.disabled():
        print(f"\n{len(plan)} SIGKILLs in rotation ({AIMED} at random times), landed: {landed}; a rotation took "
              f"{1e3 * sorted(durations)[len(durations) // 2]:.1f} ms (median of {len(durations) - 1})")
    capfd.readouterr()
    rec = recorder(str(logs), start_offset_s=3600 * len(plan), rotate_interval_s=ROTATE_CYCLES * PERIOD_S,
                   rotate_size_bytes=ROTATE_BYTES, retain_total_bytes=RETAIN_BYTES, compact=True)  # the next start
    rec.write("/qtsd/cycle", 0.0, cycle(0))
    rec.commit()
    rec.close()
    deadline = time.monotonic() + 120
    while compactions_of(logs) and time.monotonic() < deadline:  # the killed recorders' children
        time.sleep(0.1)
    assert not compactions_of(logs)
    errors = [line for line in journal.read_text().splitlines() + capfd.readouterr().err.splitlines()
              if "qtsd compact:" in line or "Traceback" in line]
    assert errors == []
    files = sorted(logs.glob("run-*/*"))
    assert files and all(f.suffix == ".mcap" for f in files), [f.name for f in files if f.suffix != ".mcap"]
    for f in files:  # as an indexed viewer opens it: the footer, the summary, a chunk index per chunk
        with open(f, "rb") as stream:
            summary = make_reader(stream).get_summary()
        assert summary is not None and summary.chunk_indexes and summary.statistics.message_count > 0, f
    total = sum(f.stat().st_size for f in files)
    with capfd.disabled():
        print(f"after the next start: {len(files)} files, every one indexed, {total} bytes (budget {RETAIN_BYTES})")
    assert total <= RETAIN_BYTES
