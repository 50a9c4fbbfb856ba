"""Following the daemon's log as it is written: no cycle lost at a rotation, a restart followed into the new run.

The record layout the tail walks is the MCAP specification's (github:foxglove/mcap,
website/docs/spec/index.md: ``<opcode u8><length u64><body>`` after the magic); the
expected messages come from the mcap library's own reader of the finished file.
"""

from __future__ import annotations

import pytest
import random
import time

from mcap.reader import make_reader

from qtsd.recording.compaction import TMP_SUFFIX
from qtsd.recording.tail import FileTail
from qtsd.recording.writer import Recorder

from helpers.live_harness import DRILL, StreamReader

QUICK_ROTATION = """
[recorder]
rotate_interval_s = 8.0   # two cycles of 4 s per file: a rotation every other cycle
compact = false           # no compaction child per file at this rate
"""


def test_a_file_read_while_it_grows_gives_every_message_once_and_never_a_torn_one(tmp_path):
    log = tmp_path / "whole.mcap"
    with Recorder(log, 1_700_000_000_000_000_000, {"config": "{}"}) as rec:
        for k in range(60):
            rec.write("/qtsd/event", k * 4.0, {"t_s": k * 4.0, "kind": "k", "detail": f"cycle {k}"})
            rec.commit()
    data = log.read_bytes()
    with open(log, "rb") as f:
        expected = [(m.log_time, m.data) for _, _, m in make_reader(f).iter_messages()]
    growing = tmp_path / "growing.mcap"
    growing.write_bytes(b"")
    tail = FileTail(growing)
    got, pos, rng = [], 0, random.Random(3)
    with open(growing, "ab") as out:
        while pos < len(data):  # the writer's bytes arrive in pieces that cut records anywhere
            step = rng.randint(1, 400)
            out.write(data[pos:pos + step])
            out.flush()
            pos += step
            got += [(m.log_time, m.data) for m in tail.poll()]
    assert got == expected
    assert tail.finished and not tail.losses


def _cycle_numbers(stream: StreamReader) -> list[int]:
    return [p["cycle"]["cycle"] for p in stream.of("cycle")]


def _wait(predicate, timeout_s: float, what: str):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.1)
    raise AssertionError(what)


@pytest.mark.slow
def test_rotations_lose_no_cycle_and_a_restart_is_followed_into_the_next_run(daemon_factory, live_factory, tmp_path):
    logs = tmp_path / "logs"
    config = tmp_path / "rotate.toml"
    config.write_text(QUICK_ROTATION)
    # (served on every address here, with the flag that allows it: it says so)
    live = live_factory("--log-dir", str(logs), "--http", "0.0.0.0:0", "--allow-remote")
    assert "warning: --http 0.0.0.0 serves other machines" in live.output()
    stream = StreamReader(live.http)
    first = daemon_factory(config=str(config), scenario=str(DRILL), speed=25.0, log_dir=logs, args=("--cycles", "40"))
    assert first.proc.wait(90) == 0, first.stderr()
    assert len(list(logs.glob("run-*/qtsd-*.mcap"))) >= 15  # it did rotate, again and again
    _wait(lambda: any(e["kind"] == "stop" for e in stream.of("event")), 30, "the first run's stop was not streamed")
    numbers = _cycle_numbers(stream)
    assert numbers == list(range(40)), numbers  # every cycle once, in order, across every rotation
    live.wait_for(lambda s: s["freshness"]["stopped"] and s["freshness"]["stale"], 10, "the stopped daemon")
    second = daemon_factory(scenario=str(DRILL), speed=25.0, log_dir=logs, args=("--cycles", "5"))
    assert second.proc.wait(90) == 0, second.stderr()
    runs = sorted(p.name for p in logs.glob("run-*"))
    assert len(runs) == 2
    _wait(lambda: _cycle_numbers(stream) == list(range(40)) + list(range(5)), 30, f"cycles: {_cycle_numbers(stream)}")
    new_runs = [p["run"] for p in stream.of("file") if p["new_run"]]
    assert ["run-" + r for r in new_runs] == runs
    assert live.state()["run"] == runs[1].removeprefix("run-")
    # it only read: the log directory holds the daemon's files and nothing else
    assert {p.relative_to(logs).parts[0] for p in logs.iterdir()} == set(runs)
    # (the daemon's own compaction of a closed file may hold its temporary beside it: qtsd.recording.compaction)
    daemons = (".mcap", ".mcap" + TMP_SUFFIX)
    assert all(p.name.startswith("qtsd-") and p.name.endswith(daemons) for r in runs for p in (logs / r).iterdir())
    stream.close()


@pytest.mark.slow
def test_with_log_file_a_next_run_that_rewrites_the_file_is_read_from_its_start(tmp_path):
    from qtsd.live.follow import LogFollower

    log, seen, files = tmp_path / "run.mcap", [], []
    follower = LogFollower(log_file=log, on_file=files.append, on_message=lambda m: seen.append(m.record["detail"]))

    def run(name: str, cycles: int):
        with Recorder(log, time.time_ns(), {"config": "{}"}) as rec:  # opened "wb", as `qtsd run --log` does
            for k in range(cycles):
                rec.write("/qtsd/event", 4.0 * k, {"t_s": 4.0 * k, "kind": "k", "detail": f"{name} {k}"})
                rec.commit()
                follower.poll()

    follower.poll()  # no file yet: it waits
    run("first", 3)
    for _ in range(30):  # it looks for a file every half second
        time.sleep(0.1)
        follower.poll()
        if len(seen) == 3:
            break
    time.sleep(0.15)
    follower.poll()  # the footer was read: it watches for the next run
    run("second", 2)
    time.sleep(0.15)
    follower.poll()
    assert seen == ["first 0", "first 1", "first 2", "second 0", "second 1"]
    assert len(files) == 2


def _killed_rotation(logs):
    """A killed recorder's run, as a SIGKILL in rotation leaves it: its last file killed with cycles in it,
    the next one 0 bytes (killed as it was made), and one more cut inside its MCAP header (magic, then
    the Header record <0x01><uint64 length>...: MCAP specification, "Magic", "Header")."""
    import os
    from pathlib import Path

    from helpers.recorder_child import kill_after

    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2])}
    last = kill_after("kill", logs, 20, env)
    (run_dir,) = logs.glob("run-*")
    (killed,) = run_dir.glob("*.mcap")
    empty = run_dir / killed.name.replace("-0001.mcap", "-0002.mcap")
    empty.write_bytes(b"")
    cut = run_dir / killed.name.replace("-0001.mcap", "-0003.mcap")
    cut.write_bytes(killed.read_bytes()[:20])  # 8 bytes of magic, then the Header's opcode and part of its length
    return last, killed, empty, cut


@pytest.mark.slow
def test_a_file_killed_as_it_was_made_is_skipped_with_one_note_and_the_cycles_before_it_are_followed(tmp_path):
    """Issue 20: `qtsd live --log-dir` followed the 0-byte file and showed no cycle."""
    from qtsd.live.follow import LogFollower
    from qtsd.recording.reader import read_run

    logs = tmp_path / "logs"
    last, killed, empty, cut = _killed_rotation(logs)
    seen, notes = [], []
    follower = LogFollower(log_dir=logs, on_file=lambda f: None, on_note=notes.append,
                           on_message=lambda m: seen.append(m.record["t_s"]) if m.topic == "/qtsd/cycle" else None)
    expected = [c["t_s"] for c in read_run(killed).cycles]
    assert len(expected) >= last + 1
    _wait(lambda: follower.poll() >= 0 and seen == expected, 10, f"cycles {seen[-3:]} of {expected[-3:]}")
    for _ in range(12):  # more scans for a later file: it says so once
        time.sleep(0.1)
        follower.poll()
    assert [n for n in notes if empty.name in n] == [n for n in notes if cut.name in n] != []
    assert len([n for n in notes if empty.name in n]) == 1, notes
    assert "0 bytes" in notes[-1] and "cut inside its MCAP header" in notes[-1] and str(killed) in notes[-1]
    assert follower.status.startswith(f"following {killed}")
    # the daemon starts again: a new run, followed from its first cycle (and its start removes the two files)
    from helpers.recorder_child import cycle, recorder

    rec = recorder(str(logs), start_offset_s=3600)
    for k in range(3):
        rec.write("/qtsd/cycle", k * 4.0, cycle(k))
        rec.commit()
    rec.close()
    _wait(lambda: follower.poll() >= 0 and seen[len(expected):] == [0.0, 4.0, 8.0], 10, f"cycles {seen[-4:]}")
    assert not empty.exists() and not cut.exists()
    follower.close()


@pytest.mark.slow
def test_qtsd_live_shows_the_last_cycle_before_a_file_killed_as_it_was_made(live_factory, tmp_path):
    logs = tmp_path / "logs"
    last, killed, empty, cut = _killed_rotation(logs)
    live = live_factory("--log-dir", str(logs))
    state = live.wait_for(lambda s: s["last"] and s["last"]["t_s"] >= last * 4.0 and s, 20, "the killed file's cycles")
    assert state["file"] == str(killed)
    status = state["freshness"]["status"]
    assert empty.name in status and cut.name in status and "no cycles" in status, status


def test_a_log_directory_that_does_not_exist_is_said_on_the_page_until_it_comes(tmp_path):
    """Issue 24: `qtsd live --log-dir` on a wrong path waited in silence. The live view may start before the
    daemon makes its directory, so it waits, saying so in its status (the page's freshness line)."""
    from qtsd.live.follow import LogFollower

    logs = tmp_path / "logs"
    notes = []
    follower = LogFollower(log_dir=logs, on_file=lambda f: None, on_message=lambda m: None, on_note=notes.append)
    follower.poll()
    follower._last_scan_s = -1e9  # the next poll looks again (a scan is every SCAN_EVERY_S)
    follower.poll()
    assert notes == [f"waiting for a log in {logs}: {logs} does not exist (yet)"]  # said once
    logs.mkdir()
    follower._last_scan_s = -1e9
    follower.poll()
    assert notes[-1] == f"waiting for a log in {logs}" and follower.status == notes[-1]
    follower.close()
