"""Start `qtsd run` as a real subprocess on the simulated plant and talk to it like an operator."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

from mcap.reader import make_reader

from qtsd.recording.reader import to_record
from qtsd.service.control_socket import request
from helpers import warm

ROOT = Path(__file__).resolve().parents[2]
# What a stop must beat: systemd kills the service once TimeoutStopSec has passed after SIGTERM
# (systemd.service(5)), so a daemon that closes its log and sets the pumps safe must be done by then.
STOP_TIMEOUT_S = float(re.search(r"^TimeoutStopSec=(\d+)s$", (ROOT / "systemd" / "qtsd.service").read_text(),
                                 re.M).group(1))


class DaemonProcess:
    def __init__(self, tmp_path: Path, config: str | None = None, scenario: str | None = None, speed: float = 50.0,
                 extra_env: dict | None = None, args: tuple = (), log_dir: Path | None = None, stderr=None,
                 prefix: tuple = ()):
        """``stderr``: where the daemon's journal goes (default: a file, see stderr());
        ``prefix``: a command line to run it under (e.g. chrt). The daemon is a fork of the warm
        interpreter (tests/helpers/warm.py)."""
        self.socket = tmp_path / "ctl.sock"
        self.log = tmp_path / "run.mcap"
        log_args = ["--log-dir", str(log_dir)] if log_dir else ["--log", str(self.log)]
        cmd = [*prefix, sys.executable, "-m", "qtsd.cli", "run", "--speed", str(speed), "--socket", str(self.socket),
               *log_args, *args]
        if config:
            cmd.insert(len(prefix) + 4, str(config))
        if scenario:
            cmd += ["--scenario", str(scenario)]
        env = dict(os.environ, PYTHONPATH=str(ROOT), **(extra_env or {}))
        self.stderr_path = tmp_path / "stderr.log"
        self._stderr = open(self.stderr_path, "wb")
        self.proc = warm.popen(cmd, env=env, stdout=subprocess.DEVNULL,
                               stderr=self._stderr if stderr is None else stderr, cwd=tmp_path)

    def wait_ready(self, timeout_s: float = 20.0) -> dict:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise AssertionError(f"qtsd run exited {self.proc.returncode}: {self.stderr()}")
            if self.socket.exists():
                try:
                    return self.ctl({"cmd": "status"})
                except Exception:
                    pass
            time.sleep(0.05)
        raise AssertionError(f"qtsd run not ready after {timeout_s} s: {self.stderr()}")

    def ctl(self, message: dict) -> dict:
        return request(self.socket, message, timeout_s=5.0)

    def wait_plant_time(self, t_s: float, timeout_s: float = 60.0) -> dict:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            status = self.ctl({"cmd": "status"})
            if status["t_s"] >= t_s:
                return status
            time.sleep(0.05)
        raise AssertionError(f"plant time {t_s} s not reached: {self.stderr()}")

    def stop(self, timeout_s: float = 10.0) -> float:
        """SIGTERM; returns how long the daemon took to exit."""
        started = time.monotonic()
        self.proc.send_signal(signal.SIGTERM)
        self.proc.wait(timeout_s)
        self._stderr.close()
        return time.monotonic() - started

    def stderr(self) -> str:
        try:
            return self.stderr_path.read_text()
        except OSError:
            return ""

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        if not self._stderr.closed:
            self._stderr.close()


def read_log(path: Path) -> dict[str, list[dict]]:
    """Every message of the log by topic, in log order (the official reader, with its summary).

    Decoded as qtsd.recording.reader decodes them (lists, NaN where a value is unknown), so that the tests
    read the cycle records whichever form the log has.
    """
    topics: dict[str, list[dict]] = {}
    with open(path, "rb") as f:
        reader = make_reader(f)
        for _, channel, message in reader.iter_messages(log_time_order=True):
            topics.setdefault(channel.topic, []).append(to_record(channel.topic, json.loads(message.data)))
    return topics


def events_of(log: dict, kind: str) -> list[dict]:
    return [e for e in log.get("/qtsd/event", []) if e["kind"] == kind]
