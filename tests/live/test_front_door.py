"""qtsd live's front door, attacked the way the red team of issue 20 found it open: slow drippers and open
page streams that took every HTTP slot, a rebound Host name, a foreign page's Origin, hand-made and
unprefixed tokens, fast guessing. Each test drives a real `qtsd live` (or its HTTP server) over real sockets
on 127.0.0.1 with a real client: http.client, urllib, curl, the websockets library.

Rules tested against: RFC 9110 section 7.2 (Host), 15.5.9 (408), 15.5.20 (421 Misdirected Request);
RFC 9112 section 3.2 (an HTTP/1.1 request without Host is a 400); RFC 6750 sections 2.1 (``Bearer``) and
3 (401 with WWW-Authenticate); RFC 6585 section 4 (429 with Retry-After); the Foxglove WebSocket protocol's
Server Info (github:foxglove/ws-protocol docs/spec.md: ``capabilities``).
"""

from __future__ import annotations

import http.client
import json
import os
import shutil
import socket
import subprocess
import threading
import time

import pytest

from helpers.live_harness import StreamReader, write_token

MINUTE_S = float(os.environ.get("QTSD_FRONT_DOOR_S", "60"))  # the 60 s; shorter only to try things out


def _port(url: str) -> int:
    return int(url.rsplit(":", 1)[1])


def _get(port: int, path: str, headers: dict | None = None, timeout_s: float = 10.0, source: str = "127.0.0.1"):
    """One request with http.client (which sends Host: 127.0.0.1:PORT unless ``headers`` give another)."""
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=timeout_s, source_address=(source, 0))
    try:
        conn.request("GET", path, headers=headers or {})
        r = conn.getresponse()
        if r.status == 200 and r.getheader("Content-Type") == "text/event-stream":
            return r.status, r.read1(), dict(r.getheaders())  # a stream goes on: its first event is enough
        return r.status, r.read(), dict(r.getheaders())
    finally:
        conn.close()


def _post(port: int, body: bytes, headers: dict, source: str = "127.0.0.1"):
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=10, source_address=(source, 0))
    try:
        conn.request("POST", "/api/control", body=body, headers={"Content-Type": "application/json", **headers})
        r = conn.getresponse()
        return r.status, json.loads(r.read()), dict(r.getheaders())
    finally:
        conn.close()


# -- slot exhaustion --------------------------------------------------------------------------------------
class Dripper(threading.Thread):
    """The red team's slow client: a request head, one byte every ``every_s``; connects again when dropped."""

    def __init__(self, port: int, every_s: float = 5.0):
        super().__init__(daemon=True)
        self.port, self.every_s = port, every_s
        self.stop = threading.Event()
        self.connections = 0
        self.replies: list[bytes] = []

    def run(self):
        request = b"GET /api/state HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Slow: " + b"a" * 10_000
        while not self.stop.is_set():
            try:
                with socket.create_connection(("127.0.0.1", self.port), timeout=30) as s:
                    self.connections += 1
                    for byte in request:
                        s.sendall(bytes([byte]))
                        if self.stop.wait(self.every_s):
                            return
            except OSError as e:  # dropped: say so, and come back at once, as an attacker would
                self.replies.append(repr(e).encode())


@pytest.mark.slow
def test_slow_drippers_and_open_streams_do_not_keep_prometheus_out_for_a_minute(live_factory, tmp_path):
    """Runs MINUTE_S (60 s): 8 drippers and 8 open page streams, /metrics and /api/state each second."""
    live = live_factory("--log-dir", str(tmp_path))  # --max-clients 8, as the default unit runs it
    port = _port(live.http)
    drippers = [Dripper(port) for _ in range(8)]
    for d in drippers:
        d.start()
    streams = [StreamReader(live.http) for _ in range(8)]
    slowest_s, answers = 0.0, []
    try:
        time.sleep(1.0)  # every dripper and stream is connected
        end = time.monotonic() + MINUTE_S
        while time.monotonic() < end:
            tick = time.monotonic()
            for path in ("/metrics", "/api/state"):
                started = time.monotonic()
                try:
                    status, body, _ = _get(port, path, timeout_s=1.0)
                except OSError as e:  # a timeout at 1 s is a failed scrape
                    status, body = repr(e), b""
                took_s = time.monotonic() - started
                slowest_s = max(slowest_s, took_s)
                answers.append((round(tick, 1), path, status, round(took_s, 3)))
                assert status == 200, answers[-5:]
                assert path != "/metrics" or b"qtsd_cycles_total" in body
            time.sleep(max(0.0, 1.0 - (time.monotonic() - tick)))
        took = sorted(a[3] for a in answers)
        print(f"\n{len(took)} answers under 8 drippers and 8 streams: median {took[len(took) // 2] * 1e3:.1f} ms, "
              f"p99 {took[int(len(took) * 0.99)] * 1e3:.1f} ms, slowest {slowest_s * 1e3:.1f} ms")
        assert slowest_s < 1.0
        # the streams stayed open all along: each had its heartbeat every second
        assert all(len(s.of("fresh")) >= MINUTE_S * 0.8 for s in streams), [len(s.of("fresh")) for s in streams]
        # and the drippers were cut off at the deadline (a 408), not served: each came back again and again
        assert all(d.connections >= max(2, MINUTE_S / 15) for d in drippers), [d.connections for d in drippers]
    finally:
        for d in drippers:
            d.stop.set()
        for s in streams:
            s.close()


@pytest.mark.slow
def test_a_request_that_drips_is_answered_408_at_its_deadline_however_often_it_drips(live_factory, tmp_path):
    live = live_factory("--log-dir", str(tmp_path))
    with socket.create_connection(("127.0.0.1", _port(live.http)), timeout=30) as s:
        started = time.monotonic()
        reply = b""
        for byte in b"GET /metrics HTTP/1.1\r\nHost: 127.0.0.1\r\nX-Slow: " + b"a" * 100:
            try:
                s.sendall(bytes([byte]))
            except OSError:
                break
            s.settimeout(0.5)
            try:
                reply += s.recv(4096)
            except TimeoutError:
                continue
            if reply or time.monotonic() - started > 10.0:
                break
        took_s = time.monotonic() - started
    assert reply.startswith(b"HTTP/1.0 408 ")
    assert "within 5 s" in json.loads(reply.split(b"\r\n\r\n", 1)[1])["error"]
    assert 4.5 < took_s < 7.0  # the daemon's own socket's 5 s (qtsd.service.control_socket.REQUEST_TIMEOUT_S)


@pytest.mark.slow
def test_page_streams_have_their_own_bounded_pool(live_factory, tmp_path):
    live = live_factory("--log-dir", str(tmp_path), "--max-clients", "2", "--max-streams", "3")
    port = _port(live.http)
    streams = [StreamReader(live.http) for _ in range(3)]
    try:
        for _ in range(3):  # more streams than --max-clients: the requests' pool is untouched
            assert _get(port, "/metrics", timeout_s=2.0)[0] == 200
        status, body, headers = _get(port, "/api/stream", timeout_s=2.0)  # a fourth tab
        assert status == 503 and headers["Retry-After"] == "5"
        assert json.loads(body)["error"] == "qtsd live is serving 3 page streams already; try again later"
    finally:
        for s in streams:
            s.close()
    deadline = time.monotonic() + 10.0  # a stream's thread sees its page gone at a heartbeat (1 s) or two
    while (status := _get(port, "/api/stream", timeout_s=2.0)[0]) == 503 and time.monotonic() < deadline:
        time.sleep(0.5)
    assert status == 200  # a stream's slot comes back


# -- DNS rebinding and foreign origins --------------------------------------------------------------------
@pytest.mark.slow
def test_a_foreign_host_gets_421_and_no_plant_data_as_curl_found_it(live_factory, tmp_path):
    live = live_factory("--log-dir", str(tmp_path))
    port = _port(live.http)
    curl = shutil.which("curl")
    for path in ("/api/state", "/metrics", "/", "/api/stream", "/live.js"):
        status, body, _ = _get(port, path, {"Host": f"evil.example:{port}"})
        assert status == 421, (path, body[:200])
        assert "does not answer to the name 'evil.example'" in json.loads(body)["error"]
        assert b"levels" not in body and str(tmp_path).encode() not in body
        if curl:  # the red team's own command
            out = subprocess.run([curl, "-s", "-o", "/dev/null", "-w", "%{http_code}", "-H",
                                  f"Host: evil.example:{port}", f"{live.http}{path}"],
                                 capture_output=True, text=True, timeout=30)
            assert out.stdout == "421", out
    for host in (f"127.0.0.1:{port}", f"localhost:{port}", "127.3.4.5", f"[::1]:{port}", "LOCALHOST."):
        assert _get(port, "/api/state", {"Host": host})[0] == 200, host
    for host, why in (("", "is not HOST or HOST:PORT"), ("a b", "is not HOST or HOST:PORT"),
                      ("127.0.0.1.evil.example", "does not answer")):
        status, body, _ = _get(port, "/metrics", {"Host": host})
        assert status in (400, 421) and why in json.loads(body)["error"], (host, body)
    # HTTP/1.1 without Host is a 400 (RFC 9112 section 3.2); HTTP/1.0 has no Host to rebind
    for version, code in ((b"HTTP/1.1", b"400"), (b"HTTP/1.0", b"200")):
        with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
            s.sendall(b"GET /api/state " + version + b"\r\n\r\n")
            assert s.recv(100).split(b" ")[1] == code


@pytest.mark.slow
def test_allow_host_adds_names_and_only_those(live_factory, tmp_path):
    live = live_factory("--log-dir", str(tmp_path), "--allow-host", "lab-pc.example.org", "--allow-host", "192.0.2.7")
    port = _port(live.http)
    for host in (f"lab-pc.example.org:{port}", "Lab-PC.example.org", "192.0.2.7:8080", f"127.0.0.1:{port}"):
        assert _get(port, "/metrics", {"Host": host})[0] == 200, host
    for host in ("example.org", "pc.example.org", "evil.lab-pc.example.org", "192.0.2.8"):
        assert _get(port, "/metrics", {"Host": host})[0] == 421, host
    assert _get(port, "/api/state", {"Origin": "http://lab-pc.example.org:8080"})[0] == 200


@pytest.mark.slow
def test_a_page_of_a_foreign_origin_gets_403(live_factory, tmp_path):
    live = live_factory("--log-dir", str(tmp_path))
    port = _port(live.http)
    status, body, _ = _get(port, "/api/stream", {"Origin": "http://evil.example"})  # an EventSource of evil's page
    assert status == 403 and "http://evil.example" in json.loads(body)["error"]
    assert _get(port, "/api/state", {"Origin": "null"})[0] == 403  # a sandboxed frame, a file: page
    assert _get(port, "/api/state", {"Origin": f"http://127.0.0.1:{port}"})[0] == 200  # the page itself


@pytest.mark.slow
def test_the_foxglove_server_cannot_check_origin_so_it_offers_nothing_but_reading(live_factory, tmp_path):
    """What docs/live.md says of Foxglove live: the SDK (0.30) gives no hook on the handshake, so a WebSocket
    opened by any site's page is served; what it is served is read-only (Server Info lists no capability:
    no client publish, parameters, services, assets). If a later SDK checks Origin, this test says so."""
    from websockets.sync.client import connect

    live = live_factory("--log-dir", str(tmp_path))
    with connect(live.ws, subprotocols=["foxglove.sdk.v1"], open_timeout=20,
                 additional_headers={"Origin": "http://evil.example"}) as ws:
        info = json.loads(ws.recv(timeout=10))
    assert info["op"] == "serverInfo" and info["capabilities"] == []


# -- token hygiene ---------------------------------------------------------------------------------------
@pytest.fixture
def control_server(tmp_path):
    """The HTTP server with control allowed, its daemon absent: a request that gets through ends at 502."""
    from qtsd.live.http import Control, LiveHTTPServer
    from qtsd.live.metrics import make_registry
    from qtsd.live.state import LiveState

    token = write_token(tmp_path / "token")
    state = LiveState(control=True)
    server = LiveHTTPServer(("127.0.0.1", 0), state, make_registry(state),
                            Control(token, str(tmp_path / "no-daemon.sock")), 8)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    yield server.server_address[1], token
    server.shutdown()
    server.server_close()


def test_only_authorization_bearer_carries_the_token(control_server):
    port, token = control_server
    body = b'{"cmd": "reset"}'
    status, reply, _ = _post(port, body, {"Authorization": f"Bearer {token}"})
    assert status == 502  # through to the daemon's (absent) socket
    assert _post(port, body, {"Authorization": f"bearer   {token}"})[0] == 502  # the scheme is case-insensitive
    status, reply, headers = _post(port, body, {"Authorization": token}, source="127.0.0.2")
    assert status == 400 and "'Bearer TOKEN'" in reply["error"]
    assert 'error="invalid_request"' in headers["WWW-Authenticate"]
    status, reply, headers = _post(port, body, {}, source="127.0.0.3")
    assert status == 401 and headers["WWW-Authenticate"] == 'Bearer realm="qtsd live"'


def test_wrong_tokens_back_their_sender_off_and_nobody_else(control_server):
    port, token = control_server
    body = b'{"cmd": "reset"}'
    looked_at, backed_off = 0, 0
    end = time.monotonic() + 3.0
    while time.monotonic() < end:  # the red team's 512 guesses a second, from one address
        status, reply, headers = _post(port, body, {"Authorization": f"Bearer {token[:-1]}x"})
        if status == 401:
            looked_at += 1
            assert 'error="invalid_token"' in headers["WWW-Authenticate"]
        else:
            assert status == 429 and int(headers["Retry-After"]) >= 1 and "too many wrong tokens" in reply["error"]
            backed_off += 1
        # meanwhile, the plant's data and another address's operator are served at once
        started = time.monotonic()
        assert _get(port, "/api/state", source="127.0.0.2")[0] == 200
        assert time.monotonic() - started < 1.0
    assert looked_at <= 3 and backed_off > 20, (looked_at, backed_off)  # 0.5 s, then 1 s, then 2 s
    assert _post(port, body, {"Authorization": f"Bearer {token}"}, source="127.0.0.2")[0] == 502
    status, reply, _ = _post(port, body, {"Authorization": f"Bearer {token}"})  # even the right one, for now
    assert status == 429
    time.sleep(float(reply["error"].split("wait ")[1].split(" s")[0]) + 0.1)
    assert _post(port, body, {"Authorization": f"Bearer {token}"})[0] == 502  # and then it is looked at


def test_incoming_requests_are_bounded_the_oldest_dropped_and_each_connection_serves_one_request():
    from qtsd.live.http import MAX_INCOMING, LiveHTTPServer
    from qtsd.live.metrics import make_registry
    from qtsd.live.state import LiveState

    state = LiveState()
    server = LiveHTTPServer(("127.0.0.1", 0), state, make_registry(state), None, 8)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    port = server.server_address[1]
    held = []
    try:
        for _ in range(MAX_INCOMING + 1):  # each a head begun and never ended
            s = socket.create_connection(("127.0.0.1", port), timeout=10)
            s.sendall(b"GET /metrics HTTP/1.1\r\n")
            held.append(s)
            time.sleep(0.01)
        reply = held[0].recv(4096)
        assert reply.startswith(b"HTTP/1.0 503 ") and b"the oldest of 64 requests still arriving" in reply
        assert _get(port, "/metrics")[0] == 200  # and a newcomer is served beside the rest
        # two requests sent at once on one connection: the first is answered, then the connection ends
        with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
            s.sendall(b"GET /api/state HTTP/1.1\r\nHost: localhost\r\n\r\nGET /metrics HTTP/1.1\r\nHost: localhost\r\n\r\n")
            out = b""
            while chunk := s.recv(65536):
                out += chunk
        assert out.count(b"HTTP/1.0 ") == 1 and b'"freshness"' in out
    finally:
        for s in held:
            s.close()
        server.shutdown()
        server.server_close()


def test_a_control_request_that_waits_for_100_continue_gets_it(control_server):
    """RFC 9110 section 10.1.1: a client may send the head alone and the body after "100 Continue"."""
    port, token = control_server
    body = b'{"cmd": "reset"}'
    with socket.create_connection(("127.0.0.1", port), timeout=10) as s:
        s.sendall(b"POST /api/control HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: application/json\r\n"
                  b"Authorization: Bearer " + token.encode() + b"\r\nExpect: 100-continue\r\n"
                  b"Content-Length: " + str(len(body)).encode() + b"\r\n\r\n")
        assert s.recv(4096) == b"HTTP/1.1 100 Continue\r\n\r\n"
        s.sendall(body)
        out = b""
        while chunk := s.recv(65536):
            out += chunk
    assert out.split(b" ")[1] == b"502" and out.count(b"100 Continue") == 0  # through to the (absent) daemon


def test_the_back_off_doubles_to_its_cap_is_per_address_and_ends_with_a_right_token():
    from qtsd.live.guard import BACKOFF_FORGET_S, FailureBackoff

    backoff = FailureBackoff()
    waits = [backoff.failed("127.0.0.1", 100.0 + k) for k in range(7)]
    assert waits == [0.5, 1.0, 2.0, 4.0, 8.0, 10.0, 10.0]
    assert backoff.wait_s("127.0.0.1", 106.0) == 10.0 and backoff.wait_s("127.0.0.1", 116.5) == 0.0
    assert backoff.wait_s("127.0.0.2", 106.0) == 0.0  # another address is not held
    backoff.succeeded("127.0.0.1")
    assert backoff.wait_s("127.0.0.1", 106.0) == 0.0 and backoff.failed("127.0.0.1", 107.0) == 0.5
    assert backoff.failed("127.0.0.1", 107.0 + BACKOFF_FORGET_S + 1) == 0.5  # an old failure is forgotten


def test_a_generated_token_is_recognised_and_a_changed_character_is_not():
    from qtsd.live.guard import is_generated_token, new_token

    token = new_token()
    assert is_generated_token(token) and len(token) == 60
    for k in range(len("qtsd-live-"), len(token)):
        if token[k] != ".":
            changed = token[:k] + ("A" if token[k] != "A" else "B") + token[k + 1:]
            assert not is_generated_token(changed), k
