"""`qtsd bench --live`: how soon a committed cycle reaches `qtsd live`'s clients, and what it costs at 4 s.

Runs the real processes: `qtsd run` on the simulated plant writing a log
directory, `qtsd live` following it, and three clients of it, as a user has
them: one Foxglove WebSocket client subscribed to /qtsd/cycle and two pages'
event streams (/api/stream). The moment a cycle is committed is taken by a
reader of the log of its own, polling every ``WATCH_S`` (qtsd.live.follow,
the same reader qtsd live uses, at 25 times its rate): the latency is from
that moment to the client's receipt of the same cycle. Targets (issue 14):
p99 within 0.5 s, and under 2 % of a core for qtsd live with three clients
at the 4 s period.
"""

from __future__ import annotations

import json
import os
import re
import struct
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np

from qtsd.errors import QtsdError

WATCH_S = 0.002
_ROOT = str(Path(__file__).resolve().parents[3])


def _start(args: list[str], out: Path) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [_ROOT, os.environ.get("PYTHONPATH")])))
    return subprocess.Popen([sys.executable, "-m", "qtsd.cli", *args], env=env, stdout=open(out, "wb"),
                            stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)


def _cpu_s(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class _Clients:
    """One Foxglove client and two page streams, each noting when (time.time()) each cycle arrived."""

    def __init__(self, http: str, ws: str):
        self.ws_at: dict[int, float] = {}  # per cycle, by its log time (ns): unique across runs
        self.page_at: list[dict[int, float]] = [{}, {}]
        self.stop = threading.Event()
        self.connected = [threading.Event() for _ in range(3)]  # the Foxglove client's, then the pages'
        self.threads = [threading.Thread(target=self._foxglove, args=(ws,), daemon=True)]
        self.threads += [threading.Thread(target=self._page, args=(http, i), daemon=True) for i in range(2)]
        for t in self.threads:
            t.start()

    def _foxglove(self, url: str) -> None:
        from websockets.exceptions import ConnectionClosed

        try:
            self._foxglove_client(url)
        except (ConnectionClosed, OSError):
            pass  # qtsd live stopped at the end of the bench

    def _foxglove_client(self, url: str) -> None:
        from websockets.sync.client import connect

        with connect(url, subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"], open_timeout=30) as ws:
            channel = None
            self.connected[0].set()
            while not self.stop.is_set():
                try:
                    frame = ws.recv(timeout=0.5)
                except TimeoutError:
                    continue
                now = time.time()
                if isinstance(frame, bytes):
                    # Message Data: opcode, uint32 subscription id, uint64 timestamp (the log time), payload
                    self.ws_at[struct.unpack_from("<Q", frame, 5)[0]] = now
                    continue
                msg = json.loads(frame)
                if msg["op"] == "advertise":
                    for c in msg["channels"]:
                        if c["topic"] == "/qtsd/cycle" and c["id"] != channel:
                            channel = c["id"]
                            ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": channel, "channelId": channel}]}))

    def _page(self, http: str, i: int) -> None:
        try:
            self._page_stream(http, i)
        except OSError:
            pass  # qtsd live stopped at the end of the bench

    def _page_stream(self, http: str, i: int) -> None:
        kind = None
        with urllib.request.urlopen(http + "/api/stream", timeout=30) as r:
            self.connected[1 + i].set()
            for raw in r:
                if self.stop.is_set():
                    return
                line = raw.decode().rstrip("\n")
                if line.startswith("event: "):
                    kind = line[7:]
                elif line.startswith("data: ") and kind == "cycle":
                    d = json.loads(line[6:])
                    self.page_at[i][d["log_time_ns"]] = time.time()


def _percentiles(latencies: list[float]) -> str:
    if not latencies:
        return "no cycle matched"
    a = np.asarray(latencies)
    return (f"median {np.median(a) * 1e3:.0f} ms, p99 {np.percentile(a, 99) * 1e3:.0f} ms, "
            f"worst {a.max() * 1e3:.0f} ms over {len(a)} cycles")


def _banner(live: subprocess.Popen, out: Path) -> tuple[str, str]:
    """qtsd live's page and Foxglove addresses, from its first line (QtsdError if it does not start)."""
    deadline = time.monotonic() + 60
    while not (m := re.search(r"page (http://\S+)/ .* Foxglove (ws://\S+)", out.read_text())):
        if live.poll() is not None or time.monotonic() > deadline:
            raise QtsdError(f"qtsd live did not start: {out.read_text()[-300:]}")
        time.sleep(0.05)
    return m.group(1), m.group(2)


class _CommitWatch:
    """When each cycle reached the disk: the log followed from a thread of its own, as qtsd live does."""

    def __init__(self, logs: Path):
        from qtsd.live.follow import LogFollower

        self.committed: dict[int, float] = {}
        self._follower = LogFollower(log_dir=logs, on_file=lambda f: None, on_message=self._seen)
        self.stop = threading.Event()
        threading.Thread(target=self._watch, daemon=True).start()

    def _seen(self, msg) -> None:
        if msg.topic == "/qtsd/cycle":
            self.committed[msg.log_time_ns] = msg.received_s

    def _watch(self) -> None:
        while not self.stop.is_set():
            self._follower.poll()
            time.sleep(WATCH_S)

    def latencies(self, arrived: dict) -> list[float]:
        return [arrived[k] - t for k, t in self.committed.items() if k in arrived]


def _latency_run(work: Path, logs: Path, cycles: int, clients: _Clients, watch: _CommitWatch, started: list) -> None:
    """A fast run (speed 20): from each committed cycle to the Foxglove client and to each page."""
    print(f"qtsd live: {cycles} cycles at a 200 ms wall period (speed 20), 1 Foxglove client, 2 pages")
    daemon = _start(["run", "--speed", "20", "--cycles", str(cycles), "--log-dir", str(logs),
                     "--socket", str(work / "ctl.sock")], work / "run1.out")
    started.append(daemon)
    if daemon.wait(cycles * 0.2 + 120) != 0:
        raise QtsdError(f"qtsd run exited {daemon.returncode}: {(work / 'run1.out').read_text()[-300:]}")
    time.sleep(1.0)
    print("  commit -> Foxglove client: " + _percentiles(watch.latencies(clients.ws_at)))
    for i in range(2):
        print(f"  commit -> page {i + 1}:          " + _percentiles(watch.latencies(clients.page_at[i])))


def _cpu_run(work: Path, logs: Path, service_s: float, live: subprocess.Popen, watch: _CommitWatch,
             started: list) -> None:
    """A run in real time at the 4 s period: the share of a core qtsd live takes."""
    n = max(2, int(service_s / 4.0) + 1)
    daemon = _start(["run", "--cycles", str(n), "--log-dir", str(logs), "--socket", str(work / "ctl.sock")],
                    work / "run2.out")
    started.append(daemon)
    while not watch.committed and daemon.poll() is None:
        time.sleep(0.05)  # from the first cycle on: the start-up of `qtsd run` is not live's cost
    cpu0, t0 = _cpu_s(live.pid), time.monotonic()
    daemon.wait(n * 4.0 + 120)
    cpu1, t1 = _cpu_s(live.pid), time.monotonic()
    share = (cpu1 - cpu0) / (t1 - t0)
    print(f"  4 s period, real time, {len(watch.committed)} cycles, 3 clients: qtsd live used "
          f"{share * 100:.2f} % of one core ({(cpu1 - cpu0) * 1e3:.0f} ms CPU in {t1 - t0:.0f} s)")


def run_live_bench(cycles: int = 150, service_s: float = 60.0) -> None:
    with tempfile.TemporaryDirectory(prefix="qtsd-bench-live-") as tmp:
        work = Path(tmp)
        logs = work / "logs"
        live = _start(["live", "--log-dir", str(logs), "--http", "127.0.0.1:0", "--listen", "127.0.0.1:0"],
                      work / "live.out")
        started = [live]  # stopped at the end, whatever happens
        try:
            clients = _Clients(*_banner(live, work / "live.out"))
            watch = _CommitWatch(logs)
            for connected in clients.connected:  # every client is there before the first cycle
                if not connected.wait(60):
                    raise QtsdError("a client of qtsd live could not connect within 60 s")
            _latency_run(work, logs, cycles, clients, watch, started)
            watch.committed.clear()
            for d in (clients.ws_at, *clients.page_at):
                d.clear()
            _cpu_run(work, logs, service_s, live, watch, started)
            print("  targets (issue 14): p99 within 500 ms; under 2 % of a core")
            watch.stop.set()
            clients.stop.set()
        finally:
            for p in reversed(started):
                if p.poll() is None:
                    p.terminate()
                    try:
                        p.wait(15)
                    except subprocess.TimeoutExpired:
                        p.kill()
