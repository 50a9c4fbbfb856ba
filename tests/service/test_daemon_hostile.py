"""`qtsd run` under hostile conditions: absurd speeds, a broken journal, a full disk behind stderr.

Each test runs the real daemon as a subprocess on the simulated plant and
judges it by what an operator sees: its exit status, its stderr, its
control socket and its MCAP log.
"""

from __future__ import annotations

import fcntl
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from qtsd.service.journal import MAX_QUEUED_LINES
from qtsd.service.daemon import MIN_PERIOD_WALL_S
from helpers import warm
from helpers.service_harness import ROOT, STOP_TIMEOUT_S, events_of, read_log

PERIOD_S = 4.0  # the built-in configuration's controller.period_s
HIGHEST_SPEED = PERIOD_S / MIN_PERIOD_WALL_S


def _run(*args, tmp_path, timeout=60, **kw):
    kw = kw or {"capture_output": True}
    return warm.run([sys.executable, "-m", "qtsd.cli", "run", "--socket", str(tmp_path / "s.sock"),
                           "--log", str(tmp_path / "x.mcap"), *args], text=True,
                          env=dict(os.environ, PYTHONPATH=str(ROOT)), timeout=timeout, **kw)


def _config(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "qtsd.toml"
    path.write_text(text)
    return path


# -- --speed ------------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("speed", ["1e6", "1e9", "1e300"])
def test_a_speed_the_loop_cannot_keep_is_refused_at_start_naming_the_limit(tmp_path, speed):
    # Before: 1e6 and 1e9 spun at 100 % CPU and ignored SIGTERM for minutes; 1e300 --cycles 3 too.
    out = _run("--speed", speed, "--cycles", "3", tmp_path=tmp_path, timeout=30)
    assert out.returncode == 2, out.stderr
    lines = out.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in out.stderr, out.stderr
    assert f"{MIN_PERIOD_WALL_S:g} s" in lines[0] and f"at most {HIGHEST_SPEED:g}" in lines[0], lines[0]
    assert not (tmp_path / "x.mcap").exists()  # refused before anything was started


@pytest.mark.slow
def test_the_limit_follows_the_configured_period(tmp_path):
    config = _config(tmp_path, "[controller]\nperiod_s = 1.0\n")
    out = _run(str(config), "--speed", str(HIGHEST_SPEED), "--cycles", "3", tmp_path=tmp_path)
    assert out.returncode == 2 and f"at most {1.0 / MIN_PERIOD_WALL_S:g}" in out.stderr, out.stderr


@pytest.mark.slow
def test_the_highest_accepted_speed_logs_every_cycle_and_stops_on_sigterm_within_the_units_stop_timeout(daemon_factory):
    d = daemon_factory(speed=HIGHEST_SPEED)
    d.wait_ready()
    d.wait_plant_time(400)  # 100 cycles at the shortest wall period
    took_s = d.stop()
    print(f"--speed {HIGHEST_SPEED:g}: SIGTERM to exit {took_s:.3f} s")
    assert d.proc.returncode == 0, d.stderr()
    assert took_s < STOP_TIMEOUT_S  # docs/operating.md's promise for SIGTERM
    log = read_log(d.log)  # closed cleanly: the official reader with the summary
    assert events_of(log, "stop")
    cycles = log["/qtsd/cycle"]
    # How well the loop keeps a 10 ms period depends on the machine's load: that is a figure for
    # `qtsd bench --loop` (which times this period), not an assertion. What must hold at any load:
    # every cycle that ran is in the log, its number counting the deadlines skipped before it.
    skipped = sum(c["skipped_deadlines"] for c in cycles)
    print(f"--speed {HIGHEST_SPEED:g}: {skipped} deadline(s) skipped in {len(cycles)} cycles")
    assert all(b["cycle"] == a["cycle"] + 1 + b["skipped_deadlines"] for a, b in zip(cycles, cycles[1:]))


# -- the journal (stderr) -------------------------------------------------------


def _sigpipe_ignored(pid: int) -> bool:
    # proc(5): SigIgn is the mask of ignored signals, bit (n - 1) for signal n
    mask = next(ln for ln in Path(f"/proc/{pid}/status").read_text().splitlines() if ln.startswith("SigIgn:"))
    return bool(int(mask.split()[1], 16) >> (13 - 1) & 1)  # SIGPIPE is 13 on Linux (signal(7))


@pytest.mark.slow
def test_a_journal_reader_that_went_away_loses_no_command_no_stop_and_no_footer(daemon_factory):
    r, w = os.pipe()
    d = daemon_factory(speed=100, stderr=w)
    os.close(w)
    before = d.wait_ready()
    os.close(r)  # the journal's reader is gone: every write to stderr is EPIPE from now on
    assert _sigpipe_ignored(d.proc.pid)  # so EPIPE is an error the journal handles, not a fatal signal
    # before the fix the next event, this command, raised BrokenPipeError and the daemon exited 1
    assert d.ctl({"cmd": "setpoint", "h2_m": 0.110, "h4_m": 0.080})["ok"]
    # 110 cycles, so that _never_held has its 100 whatever the rest of the test takes (it failed with
    # 80 s of plant time once `qtsd ctl` below started faster: 85 cycles in all)
    status = d.wait_plant_time(before["t_s"] + PERIOD_S * 110)
    assert status["setpoint_m"] == [0.110, 0.080] and status["journal_dropped_lines"] >= 1
    out = _ctl("--socket", str(d.socket))
    assert out.returncode == 0 and "line(s) dropped: stderr is broken" in out.stdout, out.stdout + out.stderr
    assert d.stop() < STOP_TIMEOUT_S and d.proc.returncode == 0
    log = read_log(d.log)  # with its footer
    assert [e for e in events_of(log, "command") if "setpoint" in e["detail"]]
    degraded = events_of(log, "journal_degraded")
    assert len(degraded) == 1 and "Broken pipe" in degraded[0]["detail"]
    stop = events_of(log, "stop")[0]["detail"]
    assert "journal line(s) dropped" in stop and not stop.endswith(" 0 journal line(s) dropped")
    cycles = log["/qtsd/cycle"]
    _never_held(cycles)


def _never_held(cycles) -> None:
    """A journal that blocks would hold the loop: no cycle, then one long gap of skipped deadlines.

    A loaded machine also skips a deadline now and then at this 10 ms wall period, so the test is for
    a hold, not for the period: no gap of a second of wall time or more (100 deadlines), and every
    cycle numbered with the deadlines skipped before it.
    """
    assert len(cycles) > 100
    assert max(c["skipped_deadlines"] for c in cycles) < 1.0 / MIN_PERIOD_WALL_S
    assert all(b["cycle"] == a["cycle"] + 1 + b["skipped_deadlines"] for a, b in zip(cycles, cycles[1:]))


@pytest.mark.slow
def test_stderr_on_a_full_disk_keeps_the_loop_and_counts_every_line(tmp_path):
    # Before: with stderr on /dev/full (ENOSPC on every write) the daemon exited after 166 cycles.
    config = _config(tmp_path, "[service]\nlog_every_cycle = true\n")
    with open("/dev/full", "wb") as full:
        out = _run(str(config), "--speed", "200", "--cycles", "300", tmp_path=tmp_path, stderr=full,
                   stdout=subprocess.DEVNULL)
    assert out.returncode == 0
    log = read_log(tmp_path / "x.mcap")
    assert len(log["/qtsd/cycle"]) + sum(c["skipped_deadlines"] for c in log["/qtsd/cycle"]) == 300
    assert "No space left on device" in events_of(log, "journal_degraded")[0]["detail"]
    dropped = int(events_of(log, "stop")[0]["detail"].split(" journal line")[0].rsplit(" ", 1)[1])
    assert dropped >= 300  # one line per cycle, none written, every one counted


@pytest.mark.slow
def test_a_stalled_journal_reader_cannot_hold_the_loop_nor_the_stop(daemon_factory, tmp_path):
    # a pipe nobody reads: once it is full a write to it blocks. F_SETPIPE_SZ (pipe(7), fcntl(2)) makes it
    # one page, so that the journal's queue fills after a few hundred lines
    r, w = os.pipe()
    fcntl.fcntl(w, fcntl.F_SETPIPE_SZ, 4096)
    config = _config(tmp_path, "[service]\nlog_every_cycle = true\n")
    d = daemon_factory(config=config, speed=HIGHEST_SPEED, stderr=w)
    os.close(w)
    try:
        before = d.wait_ready()
        status = d.wait_plant_time(before["t_s"] + 4 * (MAX_QUEUED_LINES + 100))  # a line per cycle
        assert status["journal_dropped_lines"] > 0
        assert d.ctl({"cmd": "mode", "mode": "safe"})["mode"] == "safe"
        took_s = d.stop()
        assert took_s < STOP_TIMEOUT_S and d.proc.returncode == 0
    finally:
        os.close(r)
    log = read_log(d.log)
    cycles = log["/qtsd/cycle"]
    _never_held(cycles)
    assert events_of(log, "journal_degraded") and events_of(log, "stop")


# -- the scheduler -------------------------------------------------------------


def _fifo_allowed() -> bool:
    try:
        before = os.sched_getscheduler(0), os.sched_getparam(0)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
        os.sched_setscheduler(0, *before)
        return True
    except OSError:
        return False


@pytest.mark.slow
@pytest.mark.skipif(shutil.which("chrt") is None or not _fifo_allowed(), reason="needs chrt and CAP_SYS_NICE")
def test_a_daemon_started_under_sched_fifo_says_so_and_does_not_ask_again(daemon_factory, tmp_path):
    # The unit sets CPUSchedulingPolicy=fifo itself (systemd.exec(5)), and its SystemCallFilter=~@resources
    # refuses the daemon's own sched_setscheduler (EPERM): before, the daemon then logged realtime_refused
    # while it ran under FIFO all along. chrt(1) starts it the way systemd does.
    config = _config(tmp_path, "[service]\nrealtime_priority = 20\n")
    d = daemon_factory(config=config, speed=100, prefix=("chrt", "--fifo", "10"))
    d.wait_ready()
    assert os.sched_getscheduler(d.proc.pid) == os.SCHED_FIFO
    assert os.sched_getparam(d.proc.pid).sched_priority == 10  # the one it was given, not the configured 20
    assert d.stop() < STOP_TIMEOUT_S and d.proc.returncode == 0
    start = events_of(read_log(d.log), "start")[0]["detail"]
    assert "scheduler SCHED_FIFO 10 (already set when started)" in start, start
    assert "realtime_refused" not in d.stderr()


# -- qtsd ctl --socket -----------------------------------------------------------


def _ctl(*args):
    return warm.run([sys.executable, "-m", "qtsd.cli", "ctl", *args, "status"], capture_output=True, text=True,
                          env=dict(os.environ, PYTHONPATH=str(ROOT)), timeout=30)


@pytest.mark.slow
def test_ctl_says_a_socket_path_that_is_a_regular_file_is_not_a_socket(tmp_path):
    regular = tmp_path / "control.sock"
    regular.write_text("")
    # connect(2) on a file that is not a socket fails with ECONNREFUSED, the error of a dead daemon;
    # before, ctl said "nobody is listening"
    for path, what in ((regular, "is a regular file, not a socket"), (tmp_path, "is a directory, not a socket")):
        out = _ctl("--socket", str(path))
        assert out.returncode == 2 and len(out.stderr.strip().splitlines()) == 1, out.stderr
        assert what in out.stderr and "nobody is listening" not in out.stderr, out.stderr


@pytest.mark.slow
def test_an_empty_socket_path_is_refused_not_replaced_by_the_default(tmp_path):
    # before, `--socket ""` silently talked to /run/qtsd/control.sock
    out = _ctl("--socket", "")
    assert out.returncode == 2 and "--socket: an empty path" in out.stderr and "/run/qtsd" not in out.stderr.split(
        "e.g.")[0], out.stderr
    out = _run("--socket", "", "--cycles", "2", tmp_path=tmp_path)
    assert out.returncode == 2 and "--socket: an empty path" in out.stderr and "Traceback" not in out.stderr


def _syscall_group(tool: str, group: str) -> set[str]:
    """The system calls of a systemd filter group, its nested groups expanded (systemd-analyze syscall-filter)."""
    out = subprocess.run([tool, "syscall-filter", group], capture_output=True, text=True, timeout=60).stdout
    names: set[str] = set()
    for line in out.splitlines()[1:]:
        name = line.strip()
        if name.startswith("@"):
            names |= _syscall_group(tool, name)
        elif name and not name.startswith("#"):
            names.add(name)
    return names


@pytest.mark.slow
def test_the_unit_lets_the_daemon_read_its_scheduler_but_not_set_it():
    # the premise of reading before asking: systemd.exec(5) SystemCallFilter=, with the groups as this
    # systemd defines them. The unit allows @system-service, then takes away @privileged and @resources.
    tool = shutil.which("systemd-analyze")
    if tool is None:
        pytest.skip("systemd-analyze is not installed here")
    unit = (ROOT / "systemd" / "qtsd.service").read_text().splitlines()
    filters = [ln.split("=", 1)[1].split() for ln in unit if ln.startswith("SystemCallFilter=")]
    assert filters and not filters[0][0].startswith("~"), filters  # an allow-list first
    allowed: set[str] = set()
    for names in filters:  # each line adds to the allow-list, or with "~" takes away from it
        deny = names[0].startswith("~")
        calls = set().union(*(_syscall_group(tool, n.lstrip("~")) if n.lstrip("~").startswith("@")
                              else {n.lstrip("~")} for n in names))
        allowed = allowed - calls if deny else allowed | calls
    assert {"sched_getscheduler", "sched_getparam"} <= allowed
    assert "sched_setscheduler" not in allowed
    assert "CPUSchedulingPolicy=fifo" in unit
