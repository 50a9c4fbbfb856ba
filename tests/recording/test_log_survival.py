"""Logs that survive the real world: a killed daemon, a deleted log directory, a copied killed file.

What "indexed" means, and why a killed file needs finishing: Foxglove's and Lichtblick's
player opens an MCAP file with McapIndexedReader.Initialize, which reads the footer and the
summary section; a file without a summary is streamed as "unindexed" or fails, and with no
chunk index or no channels it is not treated as indexed either (lichtblick-suite/lichtblick,
packages/suite-base/src/players/IterablePlayer/Mcap/McapIterableSource.ts,
tryCreateIndexedReader). The MCAP specification (foxglove/mcap, website/docs/spec/index.md,
"Chunk Index", "Statistics", "Footer") asks for a Chunk Index per chunk and the Schema and
Channel records in the summary. mcap's Python seeking reader (make_reader on a seekable
file, get_summary) reads exactly that summary, from the footer's summary_start.
"""

from __future__ import annotations

import pytest
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

from mcap.exceptions import McapError
from mcap.reader import make_reader

from qtsd.recording.reader import read_run, to_record
from qtsd.tools.replay import replay

ROOT = Path(__file__).resolve().parents[2]
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}
# tests/helpers is on sys.path (pyproject: pythonpath)
from helpers import warm  # noqa: E402
from helpers.recorder_child import PERIOD_S, cycle, kill_after, recorder  # noqa: E402
from helpers.service_harness import DaemonProcess  # noqa: E402


def _indexed_summary(path: Path):
    """The summary an indexed viewer reads, or None; with the cycles the indexed reader gives back."""
    with open(path, "rb") as f:
        reader = make_reader(f)  # seeking: footer -> summary_start -> summary records
        try:
            summary = reader.get_summary()
        except McapError:  # no footer where the seeking reader looks for it
            return None, []
        if summary is None:
            return None, []
        cycles = [to_record("/qtsd/cycle", json.loads(m.data))
                  for _, ch, m in reader.iter_messages(topics=["/qtsd/cycle"])]
    return summary, cycles


def _cli(*args, cwd=None):
    return warm.run([sys.executable, "-m", "qtsd.cli", *map(str, args)], env=ENV, capture_output=True,
                          text=True, timeout=60, cwd=cwd)


@pytest.mark.slow
def test_the_next_run_on_the_directory_finishes_the_file_a_killed_daemon_left(tmp_path):
    last = kill_after("kill", tmp_path, 40, ENV)
    (killed,) = tmp_path.glob("run-*/*.mcap")
    with open(killed, "rb") as f:  # as the viewer finds it: no footer, so no summary to seek to
        assert not f.read().endswith(b"\x89MCAP0\r\n")
    rec = recorder(str(tmp_path), start_offset_s=3600)  # the next run: a new run directory, same log directory
    assert rec.left_behind == [killed]
    rec.write("/qtsd/cycle", 0.0, cycle(0))
    rec.commit()
    rec.close()  # waits for the repair child, as it waits for compactions
    summary, cycles = _indexed_summary(killed)
    assert summary is not None, "the killed file has still no summary"
    assert summary.chunk_indexes, "no chunk index: an indexed viewer would not treat it as indexed"
    assert {c.topic for c in summary.channels.values()} >= {"/qtsd/cycle", "/qtsd/event"}
    assert summary.statistics is not None and summary.statistics.message_count >= last + 1
    # every committed cycle is in it, in order, as the indexed reader gives them
    assert [c["t_s"] for c in cycles][: last + 1] == [k * PERIOD_S for k in range(last + 1)]
    assert all(c["t_s"] == k * PERIOD_S for k, c in enumerate(cycles))
    # and qtsd's own reader still says how it ended
    run = read_run(killed)
    assert run.truncated and "its writer was killed" in run.losses[-1].why


@pytest.mark.slow
def test_qtsd_repair_finishes_a_copied_file_and_keeps_every_cycle(tmp_path):
    last = kill_after("kill", tmp_path / "logs", 30, ENV)
    (killed,) = (tmp_path / "logs").glob("run-*/*.mcap")
    copy = tmp_path / "copy.mcap"
    shutil.copy(killed, copy)
    out = tmp_path / "repaired.mcap"
    r = _cli("repair", copy, "-o", out)
    assert r.returncode == 0, r.stderr
    assert "its writer was killed" in r.stdout
    summary, cycles = _indexed_summary(out)
    assert summary is not None and summary.chunk_indexes
    assert len(cycles) >= last + 1 and cycles[last]["pump_flow_m3s"][0] == cycle(last)["pump_flow_m3s"][0]
    assert _indexed_summary(copy)[0] is None  # -o leaves the input as it was
    # in place: through a temporary file and a rename, the same result
    r = _cli("repair", copy)
    assert r.returncode == 0, r.stderr
    assert len(_indexed_summary(copy)[1]) == len(cycles)
    assert not list(tmp_path.glob("*.compacting"))
    r = _cli("repair", copy)  # a closed, whole file: nothing to do
    assert r.returncode == 0 and "nothing to repair" in r.stdout


@pytest.mark.slow
def test_a_file_its_recorder_still_writes_is_not_repaired_in_place(tmp_path):
    rec = recorder(str(tmp_path))
    rec.write("/qtsd/cycle", 0.0, cycle(0))
    rec.commit()
    (live,) = tmp_path.glob("run-*/*.mcap")
    r = _cli("repair", live)
    assert r.returncode == 2 and "another qtsd is writing this log" in r.stderr and len(r.stderr.strip().splitlines()) == 1
    rec.write("/qtsd/cycle", PERIOD_S, cycle(1))
    rec.commit()
    rec.close()
    assert [c["t_s"] for c in read_run(live).cycles] == [0.0, PERIOD_S]


def test_a_deleted_log_directory_is_a_fault_within_a_cycle_and_recording_goes_on(tmp_path):
    rec = recorder(str(tmp_path / "logs"))
    faults = []
    for k in range(30):
        if k == 12:
            shutil.rmtree(tmp_path / "logs")  # rm -rf of --log-dir while running
        rec.write("/qtsd/cycle", k * PERIOD_S, cycle(k))
        rec.commit()
        faults.append(rec.fault)
    rec.close()
    # the commit of cycle 12 went to the deleted file: the fault stands after it, and says how much was lost
    assert faults[:12] == [None] * 12
    assert faults[12] is not None and "was deleted with 13 cycles in it" in faults[12]
    assert faults[13:] == [None] * 17  # one cycle of alarm, then recording works again
    run = read_run(tmp_path / "logs")  # the directory is back, with a new file of the later cycles
    assert [c["t_s"] for c in run.cycles] == [k * PERIOD_S for k in range(13, 30)]
    resumed = [e for e in run.events if e["kind"] == "recording_resumed"]
    assert resumed and "13 cycles" in resumed[0]["detail"]


@pytest.mark.slow
def test_deleting_the_log_directory_of_a_running_daemon(tmp_path):
    logs = tmp_path / "logs"
    d = DaemonProcess(tmp_path, speed=40, log_dir=logs)
    try:
        d.wait_ready()
        d.wait_plant_time(40)
        shutil.rmtree(logs)
        status = d.ctl({"cmd": "status"})
        gone_at, gone_cycle = status["t_s"], status["cycle"]
        deadline = time.monotonic() + 20
        while "recorder_fault" not in d.stderr() and time.monotonic() < deadline:
            time.sleep(0.05)
        d.wait_plant_time(gone_at + 40)
        d.stop()
    finally:
        d.kill()
    alarm = next(json.loads(line) for line in d.stderr().splitlines() if "recorder_fault" in line)
    assert "was deleted with" in alarm["detail"] and "cycles in it" in alarm["detail"]
    run = read_run(logs)  # recording resumed in a new file: the later cycles are on disk after SIGTERM
    assert run.cycles and run.cycles[-1]["t_s"] >= gone_at + 40
    # within one cycle: the commit after the deletion noticed it, and the next cycle is in the new file
    assert run.cycles[0]["cycle"] <= gone_cycle + 2
    # and what is left replays from the state its first record carries, not as a failure
    report = replay(run)
    assert report.started_from_s == run.cycles[0]["t_s"] and report.reproduced, report


def _one_line_refusal(capsys, argv, victim: Path):
    from qtsd.cli.main import main

    before = victim.read_bytes() if victim.is_file() else sorted(p.name for p in victim.iterdir())
    assert main([str(a) for a in argv]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and ("that is the input" in err or "inside the input directory" in err), err
    after = victim.read_bytes() if victim.is_file() else sorted(p.name for p in victim.iterdir())
    assert after == before  # untouched


@pytest.mark.slow
def test_no_tool_writes_over_its_input(tmp_path, capsys):
    from qtsd.sim.dry_run import run_scenario
    from qtsd.scenario import load_scenario
    from qtsd.config import Config

    scenario = tmp_path / "s.toml"
    shutil.copy(ROOT / "config/scenarios/paper-table2.toml", scenario)
    log = tmp_path / "dry.mcap"
    run_scenario(load_scenario(scenario), Config(), "mpc", log)
    kill_after("kill", tmp_path / "logs", 5, ENV)
    (run_dir,) = (tmp_path / "logs").glob("run-*")
    cases = [
        (["replay", log, "--log", log], log),  # issue 10.6: this used to overwrite the log, /qtsd/sim/plant lost
        (["replay", run_dir, "--log", run_dir / "replayed.mcap"], run_dir),
        (["export", log, "--csv", log], log),
        (["export", run_dir, "--csv", run_dir], run_dir),
        (["plot", log, "-o", log], log),
        (["identify", log, "--out", log], log),
        (["sim", scenario, "--log", scenario], scenario),
        (["compare", scenario, "--out", scenario], scenario),
        (["plant", "--pty", scenario, "--log", scenario], scenario),
        (["rehearse", "drain-a2", "--scenario", scenario, "--log", scenario], scenario),
        (["run", "--scenario", scenario, "--log", tmp_path / "." / "s.toml"], scenario),
    ]
    for argv, victim in cases:
        _one_line_refusal(capsys, argv, victim)


@pytest.mark.slow
def test_a_killed_plant_leaves_a_log_of_what_it_committed(tmp_path):
    import signal

    log = tmp_path / "plant.mcap"
    plant = warm.popen([sys.executable, "-m", "qtsd.cli", "plant", "--pty", "--log", str(log), "--speed", "20"],
                             env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert plant.stdout.readline().startswith("/dev/pts/")
        deadline = time.monotonic() + 30
        states = []
        while len(states) < 5 and time.monotonic() < deadline:  # what a reader sees while it runs
            time.sleep(0.2)
            try:
                states = read_run(log).plant
            except Exception:  # noqa: BLE001 - not yet a whole chunk
                states = []
    finally:
        plant.send_signal(signal.SIGKILL)
        plant.wait()
    run = read_run(log)
    assert len(run.plant) >= 5 and run.truncated, "a killed plant must leave what it had committed"
    assert [e["kind"] for e in run.events][:1] == ["start"]
    assert all(len(s["levels_m"]) == 4 for s in run.plant)
