"""docs/live.md: the live view "only reads the log directory", holds no connection to the daemon, and "if it
falls behind or stops, the daemon does not notice". Real processes: `qtsd run` on the simulated plant on the
wall clock and a read-only `qtsd live --log-dir` following it; the live process is stopped with SIGSTOP
(signal(7): it cannot be caught, so the process runs none of its threads, reads nothing and answers nothing)
for several cycles, then continued.

What a user would notice, and what is checked:
- the daemon keeps its cycles: none in its log is an overrun or comes after skipped deadlines, none starts
  even half a period late, no `cycle_overrun` alarm is raised, and its log file grows every period while
  the viewer is stopped (the daemon commits a chunk a cycle, docs/log.md "Crash-bounded");
- its log keeps its shape: every cycle message, those written while the viewer was stopped included, holds
  to the JSON schema its channel carries in the log (what Foxglove reads it by), the cycles are one period
  apart with none missing, and each comes with its one `/qtsd/sim/plant` message, as before the stop;
- the viewer catches up once continued, to the daemon's last cycle;
- no connection to the daemon's control socket exists at any point: Linux lists every socket bound to a
  path in /proc/net/unix with that path, the listener and each accepted connection alike (proc(5),
  /proc/net/unix; checked here with a socket pair of the test's own), so an entry for the daemon's socket
  other than its listener (flag __SO_ACCEPTCON, 0x10000) is a client, and there is none;
- the viewer holds every file of the log directory it has open read-only (/proc/PID/fdinfo's flags,
  proc(5)).
"""

from __future__ import annotations

import json
import os
import signal
import socket
import time
from pathlib import Path

import jsonschema
import pytest
from mcap.reader import make_reader

from helpers.live_harness import LiveProcess
from helpers.service_harness import DaemonProcess, read_log

SPEED = 10.0  # the 4 s period in 0.4 s of wall time
PERIOD_S = 4.0
STOPPED_CYCLES = 12
ACCEPTCON = 0x10000  # __SO_ACCEPTCON in /proc/net/unix's Flags: a listening socket (include/linux/net.h)


def clients_of(path: Path) -> list[str]:
    """The inodes of the connections accepted on the Unix socket bound to ``path`` (its listener left out)."""
    found = []
    with open("/proc/net/unix") as f:
        next(f)
        for line in f:
            cols = line.split()
            if len(cols) >= 8 and cols[7] == str(path) and not int(cols[3], 16) & ACCEPTCON:
                found.append(cols[6])
    return found


def closed_by_the_daemon(path: Path, timeout_s: float = 10.0) -> None:
    """Wait until the daemon has dropped the test's own `status` connection (it does so in its loop's next
    serve turn, after the client has gone), so that what is seen afterwards is not the test's."""
    deadline = time.monotonic() + timeout_s
    while clients_of(path) and time.monotonic() < deadline:
        time.sleep(0.02)
    assert clients_of(path) == [], "the test's own connection to the daemon was not closed"


def invalid_cycles(logs: Path) -> list[str]:
    """Each cycle message of the log checked against the JSON schema its own channel carries (as Foxglove
    reads it): what fails, by its t_s."""
    failed = []
    for f in sorted(logs.rglob("*.mcap")):
        with open(f, "rb") as stream:
            for schema, _channel, message in make_reader(stream).iter_messages(topics=["/qtsd/cycle"]):
                record = json.loads(message.data)
                try:
                    jsonschema.validate(record, json.loads(schema.data))
                except jsonschema.ValidationError as e:
                    failed.append(f"{record.get('t_s')}: {e.message}")
    return failed


def state_of(pid: int) -> str:
    """The process's state letter in /proc/PID/stat (proc(5)): T once stopped by a signal."""
    return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]


def files_open_under(pid: int, folder: Path) -> dict[str, int]:
    """Every file under ``folder`` that process ``pid`` holds open, with its access mode (O_ACCMODE bits)."""
    held = {}
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            target = os.readlink(f"/proc/{pid}/fd/{fd}")
            flags = next(int(line.split()[1], 8) for line in open(f"/proc/{pid}/fdinfo/{fd}") if line.startswith("flags:"))
        except (OSError, StopIteration):
            continue  # closed meanwhile
        if target.startswith(str(folder) + os.sep):
            held[target] = flags & os.O_ACCMODE
    return held


def test_clients_of_sees_an_accepted_connection(tmp_path):
    """The check below can fail: a connection of the test's own to a socket is seen, and then gone."""
    path = tmp_path / "probe.sock"
    server = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    server.bind(str(path))
    server.listen()
    assert clients_of(path) == []
    client = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    client.connect(str(path))
    accepted, _ = server.accept()
    assert len(clients_of(path)) == 1
    for s in (accepted, client, server):
        s.close()
    assert clients_of(path) == []


@pytest.mark.slow
def test_a_stopped_live_view_goes_unnoticed_by_the_daemon_and_never_reaches_its_socket(tmp_path):
    logs = tmp_path / "logs"
    daemon = DaemonProcess(tmp_path, speed=SPEED, log_dir=logs)
    live = None
    try:
        daemon.wait_ready(60)
        live = LiveProcess(tmp_path, "--log-dir", str(logs))  # read-only, the default
        live.wait_for(lambda s: s["last"], 60, "a first cycle")
        before = daemon.ctl({"cmd": "status"})["t_s"]
        closed_by_the_daemon(daemon.socket)
        seen_clients: set[str] = set()
        for _ in range(20):  # the viewer running: no connection to the daemon
            seen_clients.update(clients_of(daemon.socket))
            time.sleep(0.05)

        os.kill(live.proc.pid, signal.SIGSTOP)
        deadline = time.monotonic() + 5
        while state_of(live.proc.pid) != "T" and time.monotonic() < deadline:  # the signal is delivered async
            time.sleep(0.01)
        stopped_at = time.monotonic()
        assert state_of(live.proc.pid) == "T"
        held = files_open_under(live.proc.pid, logs)
        sizes = []
        while time.monotonic() - stopped_at < STOPPED_CYCLES * PERIOD_S / SPEED:
            seen_clients.update(clients_of(daemon.socket))
            sizes.append((time.monotonic(), sum(f.stat().st_size for f in logs.rglob("*.mcap"))))
            time.sleep(PERIOD_S / SPEED / 4)
        stopped_until = time.monotonic()
        assert state_of(live.proc.pid) == "T"  # stopped all along
        os.kill(live.proc.pid, signal.SIGCONT)
        after = daemon.ctl({"cmd": "status"})["t_s"]
        closed_by_the_daemon(daemon.socket)

        caught_up = live.wait_for(lambda s: s["last"] and s["last"]["t_s"] >= after and s["last"], 60,
                                  "the viewer catching up with the daemon")
        held.update(files_open_under(live.proc.pid, logs))
        for _ in range(20):
            seen_clients.update(clients_of(daemon.socket))
            time.sleep(0.05)
    finally:
        if live is not None:
            if live.proc.poll() is None:
                os.kill(live.proc.pid, signal.SIGCONT)  # a stopped process acts on SIGTERM only once continued
            live.stop()
        if daemon.proc.poll() is None:
            daemon.stop()  # SIGTERM: the daemon closes its log (footer, summary)
        daemon.kill()

    assert seen_clients == set(), "a connection to the daemon's control socket"
    assert held and all(mode == os.O_RDONLY for mode in held.values()), held
    assert caught_up["t_s"] >= after

    # the daemon's log grew every period while the viewer was stopped (it commits a chunk a cycle)
    wall_period_s = PERIOD_S / SPEED
    stalled = [(round(t - stopped_at, 2), size) for t, size in sizes
               if any(u >= t + 1.5 * wall_period_s for u, _ in sizes)
               and next(later for u, later in sizes if u >= t + 1.5 * wall_period_s) <= size]
    assert stalled == [] and len({size for _, size in sizes}) >= STOPPED_CYCLES - 1, sizes

    records: dict[str, list[dict]] = {}
    for f in sorted(logs.rglob("*.mcap")):
        for topic, messages in read_log(f).items():
            records.setdefault(topic, []).extend(messages)
    cycles = records["/qtsd/cycle"]
    stopped = [c for c in cycles if before < c["t_s"] <= after]
    earlier = [c for c in cycles if c["t_s"] <= before]
    assert len(stopped) >= STOPPED_CYCLES - 1, (before, after, len(stopped))
    assert all(b["t_s"] - a["t_s"] == PERIOD_S for a, b in zip(cycles, cycles[1:]))  # not one period missing
    late = [(c["t_s"], c["start_error_s"], c["overrun"], c["skipped_deadlines"]) for c in stopped + earlier
            if c["overrun"] or c["skipped_deadlines"] or c["start_error_s"] >= PERIOD_S / SPEED / 2]
    assert late == [], late
    alarms = [e for e in records.get("/qtsd/event", []) if "cycle_overrun" in str(e)]
    assert alarms == [], alarms
    assert invalid_cycles(logs) == []
    plant_times = [p["t_s"] for p in records["/qtsd/sim/plant"]]  # the plant's truth, sampled at each cycle

    def plant_messages(c):
        return sum(c["t_s"] <= t < c["t_s"] + PERIOD_S for t in plant_times)

    assert {plant_messages(c) for c in stopped} == {plant_messages(c) for c in earlier} == {1}
    assert stopped_until - stopped_at >= STOPPED_CYCLES * PERIOD_S / SPEED
