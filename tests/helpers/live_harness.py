"""Start `qtsd live` as a real subprocess, and read its page's stream as a browser does (tests/live)."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
import urllib.error
import urllib.request
from pathlib import Path
from helpers import warm

ROOT = Path(__file__).resolve().parents[2]
DRILL = ROOT / "config" / "scenarios" / "fault-drill.toml"
BANNER = re.compile(r"page (http://\S+)/ metrics \S+ Foxglove (ws://\S+) following")


class LiveProcess:
    def __init__(self, tmp_path: Path, *args: str):
        self.out_path = tmp_path / f"live-{time.monotonic_ns()}.out"
        self._out = open(self.out_path, "wb")
        cmd = [sys.executable, "-m", "qtsd.cli", "live", "--http", "127.0.0.1:0", "--listen", "127.0.0.1:0", *args]
        self.proc = warm.popen(cmd, env=dict(os.environ, PYTHONPATH=str(ROOT)), stdout=self._out,
                                     stderr=subprocess.STDOUT, cwd=tmp_path)
        self.http, self.ws = self._wait_banner()

    def _wait_banner(self, timeout_s: float = 60.0):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            m = BANNER.search(self.output())
            if m:
                return m.group(1), m.group(2)
            if self.proc.poll() is not None:
                raise AssertionError(f"qtsd live exited {self.proc.returncode}: {self.output()}")
            time.sleep(0.05)
        raise AssertionError(f"qtsd live did not start: {self.output()}")

    def output(self) -> str:
        return self.out_path.read_text(errors="replace")

    def get(self, path: str, timeout_s: float = 10.0) -> tuple[int, bytes, dict]:
        try:
            with urllib.request.urlopen(self.http + path, timeout=timeout_s) as r:
                return r.status, r.read(), dict(r.headers)
        except urllib.error.HTTPError as e:
            return e.code, e.read(), dict(e.headers)

    def state(self) -> dict:
        return json.loads(self.get("/api/state")[1])

    def post(self, path: str, body: bytes, headers: dict) -> tuple[int, dict]:
        req = urllib.request.Request(self.http + path, data=body, method="POST", headers=headers)
        try:
            with urllib.request.urlopen(req, timeout=15) as r:
                return r.status, json.loads(r.read())
        except urllib.error.HTTPError as e:
            return e.code, json.loads(e.read())

    def wait_for(self, predicate, timeout_s: float = 60.0, what: str = "the condition"):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            value = predicate(self.state())
            if value:
                return value
            time.sleep(0.1)
        raise AssertionError(f"qtsd live: {what} not seen within {timeout_s} s; {self.output()}")

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._out.close()
        return self.proc.returncode


class StreamReader:
    """The page's Server-Sent Events, read in a thread as a browser's EventSource reads them."""

    def __init__(self, url: str):
        self.events: list[tuple[str, dict]] = []
        self._resp = urllib.request.urlopen(url + "/api/stream", timeout=30)
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        kind = None
        try:
            for raw in self._resp:
                line = raw.decode().rstrip("\n")
                if line.startswith("event: "):
                    kind = line[7:]
                elif line.startswith("data: "):
                    self.events.append((kind, json.loads(line[6:])))
        except (OSError, ValueError):
            pass

    def of(self, kind: str) -> list[dict]:
        return [p for k, p in list(self.events) if k == kind]

    def close(self):
        try:
            self._resp.close()
        except OSError:
            pass


def followed_to_end(log: Path):
    """The page's state (qtsd.live.state.LiveState) once it has followed the file ``log`` from its start to its
    end, as `qtsd live` follows one file (qtsd.live.follow.LogFollower), in this process."""
    from qtsd.live.follow import LogFollower
    from qtsd.live.state import LiveState

    state = LiveState()
    follower = LogFollower(log_file=log, on_file=state.on_file, on_message=state.on_message)
    try:
        while follower.poll():
            pass
    finally:
        follower.close()
    return state


def write_token(path: Path, mode: int = 0o640, token: str | None = None) -> str:
    """A token file as an operator makes one: `qtsd live --new-token`'s form unless ``token`` says otherwise."""
    from qtsd.live.guard import new_token

    token = new_token() if token is None else token
    path.write_text(token + "\n")
    os.chmod(path, mode)
    return token


def start_browser(width: int = 1280, height: int = 1250):
    """Debian's chromium, headless, through selenium, its window width x height pixels; the test is skipped
    where it is not installed."""
    import shutil

    import pytest
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    chromium = shutil.which("chromium")
    driver = shutil.which("chromedriver") or "/usr/bin/chromedriver"
    if chromium is None or not Path(driver).exists():
        pytest.skip("chromium and chromium-driver (Debian packages; .ci/run installs them) are not installed")
    options = webdriver.ChromeOptions()
    options.binary_location = chromium
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                f"--window-size={width},{height}"):
        options.add_argument(arg)
    return webdriver.Chrome(service=Service(driver), options=options)
