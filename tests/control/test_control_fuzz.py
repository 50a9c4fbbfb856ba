"""Fuzzing the control socket of a real running daemon, and its client slots under a slow-drip attack.

The protocol (docs/operating.md, "Operating the plant", qtsd/service/control_socket.py):
one JSON object per line, one reply per line. JSON is RFC 8259's, which has
no NaN or Infinity tokens (section 6: "Numeric values that cannot be
represented ... such as Infinity and NaN are not permitted"), though
Python's json module accepts them by default.

Every fuzz case is one line that must be refused. It is followed on the same
connection by a status request (the sentinel), so "exactly one reply per
case" is checked without any timing: the next line after the case's reply
is the sentinel's.
"""

from __future__ import annotations

import json
import random
import socket
import time

import pytest

from qtsd.service.control_socket import REQUEST_TIMEOUT_S
from helpers.service_harness import DaemonProcess, events_of, read_log

pytestmark = pytest.mark.slow  # starts processes or waits on the wall clock (tests/helpers/lanes.py)

SEED = 20261216
MAX_REQUEST_BYTES = 4096  # service.max_request_bytes' default

VALID = [
    {"cmd": "setpoint", "h2_m": 0.10, "h4_m": 0.075},
    {"cmd": "mode", "mode": "manual", "flows_m3s": [6e-6, 5e-6]},
    {"cmd": "reset", "tank": "T2"},
    {"cmd": "ack", "alarm": "sensor_failed:h2"},  # well formed; refused by name while no such alarm waits
    {"cmd": "experiment", "name": "drain-a2", "steps": [{"flows_m3s": [0.0, 0.0], "hold_s": 60.0}]},
]
# Values no field of any command accepts: wrong types, non-finite or absurd numbers, deep structures.
BAD_VALUES = [None, True, False, "", "0.1", "auto ", [], {}, [0.1], [[1e-6, 1e-6]], {"h2_m": 0.1}, -1, -0.1,
              1e308, -1e308, 5e-324, 10 ** 300, -(10 ** 300), 2 ** 64, 1e6, "\u0000", "\ud800", "T5", "t2",
              "x" * 100, [None, None], [1e-6], [1e-6, 1e-6, 1e-6], ["1e-6", "1e-6"], [True, False]]
# Except where a field takes what the list above holds: any 1-64 character name is a name, and any
# hold in (0, 86400] s a hold (qtsd/runtime/commands.py, docs/operating.md).
BAD_FOR = {"name": [None, True, "", "x" * 65, [], {}, 1, 10 ** 300, ["drain"]],
           "hold_s": [None, True, "60", 0, 0.0, -1, -5e-324, 86400.5, 1e308, 10 ** 300, [], {}, [60.0]]}


def _dumps(value) -> str:
    return json.dumps(value, allow_nan=True)


class Cases:
    """(kind, line) pairs from a seeded generator; the kind says what the reply must name."""

    def __init__(self, seed: int):
        self.rng = random.Random(seed)

    def random_bytes(self):
        n = self.rng.randrange(1, 200)
        line = bytes(self.rng.randrange(256) for _ in range(n)).replace(b"\n", b" ")
        return "garbage", line

    def truncated(self):  # a JSON object cut before its closing brace is never valid JSON
        text = _dumps(self.rng.choice(VALID))
        return "not_json", text[: self.rng.randrange(1, len(text) - 1)].encode()

    def wrong_value(self):
        request = json.loads(_dumps(self.rng.choice(VALID)))
        key = self.rng.choice([k for k in request if k != "cmd"])
        if key == "steps" and self.rng.random() < 0.5:  # inside a step
            inner = self.rng.choice(["flows_m3s", "hold_s"])
            request["steps"][0][inner] = self.rng.choice(BAD_FOR.get(inner, BAD_VALUES))
        elif key == "flows_m3s" and self.rng.random() < 0.5:  # one of the two pumps
            request["flows_m3s"][self.rng.randrange(2)] = self.rng.choice(BAD_VALUES)
        else:
            request[key] = self.rng.choice(BAD_FOR.get(key, BAD_VALUES))
        return "refused", _dumps(request).encode()

    def unknown_key(self):
        request = dict(self.rng.choice(VALID + [{"cmd": "status"}]))
        request[self.rng.choice(["force", "h1_m", "Cmd", "", "mode2"])] = self.rng.choice(BAD_VALUES)
        return "unknown_key", _dumps(request).encode()

    def unknown_cmd(self):
        cmd = self.rng.choice(["launch", "STATUS", "status ", "", "set point", "shutdown", "exec",
                               None, 1, [], {}, True, "\u00e9tat"])
        return "unknown_cmd", _dumps({"cmd": cmd}).encode()

    def huge_number(self):
        digits = self.rng.randrange(300, 4001)  # 4000 digits: "internal error: OverflowError" before
        number = self.rng.choice("123456789") + "".join(self.rng.choice("0123456789") for _ in range(digits - 1))
        base = dict(self.rng.choice(VALID[:2]))
        key = "h2_m" if base["cmd"] == "setpoint" else "flows_m3s"
        value = number if key == "h2_m" else f"[{number}, 1e-6]"
        text = _dumps(base).replace(_dumps(base[key]), value, 1)
        return "huge_number", text.encode()

    def non_finite(self):
        token = self.rng.choice(["NaN", "Infinity", "-Infinity"])
        base = dict(self.rng.choice(VALID[:2]))
        key = "h2_m" if base["cmd"] == "setpoint" else "flows_m3s"
        value = token if key == "h2_m" else f"[{token}, 1e-6]"
        return "non_finite", _dumps(base).replace(_dumps(base[key]), value, 1).encode()

    def deep(self):
        opener, closer = self.rng.choice([("[", "]"), ('{"a":', "}")])
        head, tail = self.rng.choice([("", ""), ('{"cmd": "setpoint", "h2_m": ', ', "h4_m": 0.07}')])
        fits = (MAX_REQUEST_BYTES - len(head) - len(tail) - 1) // (len(opener) + len(closer))
        depth = min(fits, self.rng.choice([9, 50, 500, 999, 1000, 2000]))  # 2000: a dropped connection before
        return "deep", (head + opener * depth + "1" + closer * depth + tail).encode()

    def not_an_object(self):
        return "not_object", self.rng.choice([b"[1, 2]", b'"status"', b"1", b"null", b"true", b"[]", b'""'])

    def bad_utf8(self):
        return "not_json", self.rng.choice([b"\xff\xfe", b'{"cmd": "\xc3("}', b'{"cmd": "status"\x80}'])

    def all(self, n: int):
        kinds = [self.random_bytes, self.truncated, self.wrong_value, self.wrong_value, self.unknown_key,
                 self.unknown_cmd, self.huge_number, self.non_finite, self.deep, self.not_an_object, self.bad_utf8]
        return [self.rng.choice(kinds)() for _ in range(n)]


NAMED = {  # what an error reply must name for each kind of case
    "unknown_cmd": ("unknown cmd",),
    "unknown_key": ("unknown key",),
    "huge_number": ("finite number", "digits"),
    "non_finite": ("NaN", "Infinity"),
    "deep": ("nested",),
    "not_object": ("JSON object",),
}


@pytest.fixture
def daemon(tmp_path):
    d = DaemonProcess(tmp_path, speed=50)
    yield d
    d.kill()


def test_every_malformed_request_gets_one_clear_error_and_changes_nothing(daemon):
    cases = Cases(SEED).all(600)
    before = daemon.wait_ready()
    sentinel = b'{"cmd": "status"}\n'
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as c:
        c.connect(str(daemon.socket))
        c.settimeout(10)
        f = c.makefile("rb")
        for n, (kind, line) in enumerate(cases):
            assert b"\n" not in line and len(line) <= MAX_REQUEST_BYTES
            c.sendall(line + b"\n" + sentinel)
            reply = json.loads(f.readline())
            status = json.loads(f.readline())  # the very next line is the sentinel's: one reply per case
            case = f"case {n} ({kind}): {line[:120]!r} -> {reply}"
            assert reply["ok"] is False and reply["error"], case
            assert "internal error" not in reply["error"] and "Traceback" not in reply["error"], case
            assert len(reply["error"]) < 400, case  # one line an operator can read, not the request echoed
            if kind in NAMED:
                assert any(word in reply["error"] for word in NAMED[kind]), case
            assert status["ok"] is True and "cycle" in status, case
            assert status["setpoint_m"] == before["setpoint_m"] and status["mode"] == before["mode"], case
    assert daemon.proc.poll() is None  # still running
    after = daemon.ctl({"cmd": "status"})
    assert after["cycle"] > before["cycle"] and after["setpoint_m"] == before["setpoint_m"]
    assert after["mode"] == before["mode"] and after["experiment"] is None
    assert daemon.stop() < 2.0 and daemon.proc.returncode == 0
    assert "control_error" not in daemon.stderr()  # no case reached the handler's last-resort catch
    log = read_log(daemon.log)
    assert not events_of(log, "command") and not events_of(log, "experiment_start")
    kinds = {k for k, _ in cases}
    assert kinds >= set(NAMED) | {"garbage", "not_json", "refused"}


def test_slow_drip_clients_cannot_lock_an_operator_out(daemon):
    # Before: 16 clients that each sent one byte every 10 s kept `qtsd ctl status` at
    # "too many clients (max 16)" for as long as they kept dripping.
    daemon.wait_ready()
    drips = []
    for _ in range(16):  # max_clients' default
        s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        s.connect(str(daemon.socket))
        s.sendall(b"{")
        drips.append(s)
    time.sleep(0.5)
    for s in drips:
        s.sendall(b" ")  # still "active": each sent a byte just now
    reply = daemon.ctl({"cmd": "status"})  # a new client gets a slot: the least recently active was dropped
    assert reply["ok"] is True, reply
    told = [_closed_by_peer(s) for s in drips]
    dropped = [t for t in told if t is not None]
    assert len(dropped) >= 1 and all("least recently active" in t for t in dropped), told
    # an incomplete request older than REQUEST_TIMEOUT_S is dropped however often it drips
    until = time.monotonic() + REQUEST_TIMEOUT_S + 2.0
    while time.monotonic() < until:
        for s in drips:
            try:
                s.sendall(b" ")
            except OSError:
                pass
        time.sleep(0.5)
    told = [_closed_by_peer(s) for s in drips]
    assert all(t is not None for t in told), told
    assert sum("incomplete request: no end of line within" in t for t in told) >= len(drips) - len(dropped)
    for s in drips:
        s.close()
    assert daemon.ctl({"cmd": "status"})["ok"]
    assert daemon.stop() < 2.0


def _closed_by_peer(s: socket.socket, timeout_s: float = 0.2) -> str | None:
    """What the daemon said before it hung up on s; None if it has not hung up."""
    s.settimeout(timeout_s)
    said = b""
    try:
        while True:
            data = s.recv(4096)
            if not data:
                return said.decode()
            said += data
    except (ConnectionResetError, BrokenPipeError):
        return said.decode()
    except TimeoutError:
        return None


def test_a_number_beyond_pythons_digit_limit_is_refused_clearly(tmp_path):
    # Python refuses to convert an integer of more than 4300 digits (sys.int_info.default_max_str_digits,
    # CVE-2020-10735), so json.loads raises a ValueError that names a Python function; the reply must not.
    config = tmp_path / "qtsd.toml"
    config.write_text("[service]\nmax_request_bytes = 8192\n")
    d = DaemonProcess(tmp_path, config=str(config), speed=50)
    try:
        d.wait_ready()
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as c:
            c.connect(str(d.socket))
            c.settimeout(10)
            c.sendall(b'{"cmd": "setpoint", "h2_m": ' + b"7" * 5000 + b', "h4_m": 0.07}\n')
            reply = json.loads(c.makefile("rb").readline())
        assert reply["ok"] is False and "4300 digits" in reply["error"], reply
        assert "sys." not in reply["error"] and "internal error" not in reply["error"], reply
        assert d.ctl({"cmd": "status"})["ok"]
    finally:
        d.kill()
