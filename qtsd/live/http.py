"""The HTTP side of qtsd live: the page, its JSON and stream, /metrics, and the optional control requests.

``GET /`` the page (qtsd/live/page/), ``GET /api/state`` everything the page
draws, ``GET /api/stream`` Server-Sent Events (one ``cycle`` per cycle, each
``event``, and a ``fresh`` heartbeat every second that says how old the data
are), ``GET /metrics`` Prometheus, ``POST /api/control`` (with
``--allow-control``) a setpoint, mode, trip reset, alarm acknowledgement or model command forwarded to the
daemon's control socket.

The front door (the rules and their sources: qtsd.live.guard): a request
arrives in whole, head and body, within ``REQUEST_DEADLINE_S`` of its
connection, however it drips (408 after, as the daemon's control socket
drops a request after its REQUEST_TIMEOUT_S); until then it holds no
thread. A whole request takes one from a bounded pool: ``max_clients``
requests in service, and apart ``max_streams`` page streams (more get 503
at once). A Host that is not a loopback name or an ``--allow-host`` name
gets 421, a foreign Origin 403; a control request needs ``Authorization:
Bearer <token>``, and wrong tokens back their sender off (429). A socket
timeout on every read and write, a body of at most ``MAX_BODY_BYTES``, one
request per connection; a stream whose page reads too slowly is dropped
(qtsd.live.state.Subscriber).
"""

from __future__ import annotations

import hmac
import io
import queue
import selectors
import socket
import sys
import threading
import time
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, HTTPServer
from importlib import resources

import orjson

from qtsd.errors import QtsdError
from qtsd.live.guard import FailureBackoff, HostPolicy, bearer_token
from qtsd.live.metrics import render
from qtsd.service.control_socket import REQUEST_TIMEOUT_S
from qtsd.service.control_socket import request as daemon_request

MAX_BODY_BYTES = 4096  # the daemon's own bound on a request (service.max_request_bytes)
REQUEST_DEADLINE_S = REQUEST_TIMEOUT_S  # a request's head and body arrive within this of its connection (5 s)
MAX_INCOMING = 64  # connections whose request is still arriving; beyond it the oldest is dropped
MAX_HEAD_BYTES = 128 * 1024  # the gate stops waiting for a head this long; the handler says what is too long
SOCKET_TIMEOUT_S = 10.0  # a client that reads nothing this long is dropped
HEARTBEAT_S = 1.0
# what the page may ask (model: model.adaptation's status, freeze, resume, adopt, revert); experiments stay
# with qtsd ctl
CONTROL_COMMANDS = ("setpoint", "mode", "reset", "ack", "model")
PAGE_FILES = {"/": ("index.html", "text/html; charset=utf-8"),
              "/live.js": ("live.js", "text/javascript; charset=utf-8")}
SECURITY_HEADERS = {"Content-Security-Policy": "default-src 'self'; style-src 'self' 'unsafe-inline'",
                    "X-Content-Type-Options": "nosniff", "Referrer-Policy": "no-referrer",
                    "X-Frame-Options": "DENY", "Cache-Control": "no-store"}


def _page_file(name: str) -> bytes:
    return resources.files("qtsd.live").joinpath("page", name).read_bytes()


class Control:
    """Forwarding control requests to the daemon: the token, and the socket ``qtsd ctl`` uses."""

    def __init__(self, token: str, socket_path: str):
        self.token = token.encode()
        self.socket_path = socket_path
        self.backoff = FailureBackoff()

    def authorised(self, header: str | None) -> bool:
        given = bearer_token(header)
        return given is not None and hmac.compare_digest(given.encode(), self.token)

    def forward(self, message: dict) -> dict:
        return daemon_request(self.socket_path, message, timeout_s=5.0)


class _Incoming:
    """A connection whose request is still arriving: the gate holds it, with no thread, until it is whole."""

    __slots__ = ("sock", "address", "data", "deadline_s", "request_end", "continued")

    def __init__(self, sock: socket.socket, address, now_s: float):
        self.sock, self.address = sock, address
        self.data = bytearray()
        self.deadline_s = now_s + REQUEST_DEADLINE_S
        self.request_end: int | None = None  # where the body ends, once the head is in
        self.continued = False  # the gate sent "100 Continue" (RFC 9110 section 10.1.1)


class LiveHTTPServer(HTTPServer):
    """One gate thread reads every request in whole (head and body, within REQUEST_DEADLINE_S) without a
    thread per connection; only a whole request takes a thread, from one of two bounded pools: at most
    ``max_clients`` requests in service, and, apart, at most ``max_streams`` page streams. So neither
    slow senders nor open pages can take the threads /metrics and /api/state need."""

    allow_reuse_address = True
    request_queue_size = 64

    def __init__(self, address, state, registry, control: Control | None, max_clients: int,
                 max_streams: int = 16, hosts: HostPolicy | None = None):
        self.state, self.registry, self.control = state, registry, control
        self.hosts = hosts or HostPolicy()
        self.max_clients, self.max_streams = max_clients, max_streams
        self._requests = threading.BoundedSemaphore(max_clients)
        self._streams = threading.BoundedSemaphore(max_streams)
        self._incoming: dict[int, _Incoming] = {}
        self._stop, self._stopped = threading.Event(), threading.Event()
        self.stopping = threading.Event()
        self.page = {path: (_page_file(name), kind) for path, (name, kind) in PAGE_FILES.items()}
        super().__init__(address, Handler)

    # -- the gate -----------------------------------------------------------------------------------------
    def serve_forever(self, poll_interval: float = 0.25) -> None:
        self._stopped.clear()
        self.socket.setblocking(False)
        with selectors.DefaultSelector() as sel:
            sel.register(self.socket, selectors.EVENT_READ)
            try:
                while not self._stop.is_set():
                    now = time.monotonic()
                    first = min((c.deadline_s for c in self._incoming.values()), default=now + poll_interval)
                    for key, _ in sel.select(max(0.0, min(poll_interval, first - now))):
                        if key.fileobj is self.socket:
                            self._accept(sel)
                        else:
                            self._receive(sel, key.data)
                    self._expire(sel, time.monotonic())
            finally:
                for c in list(self._incoming.values()):
                    self._close(sel, c)
                self._stop.clear()
                self._stopped.set()

    def shutdown(self) -> None:
        """Stop the gate (call it while serve_forever runs in another thread); streams end with ``stopping``."""
        self.stopping.set()
        self._stop.set()
        self._stopped.wait()

    def _accept(self, sel) -> None:
        for _ in range(self.request_queue_size):
            try:
                sock, address = self.socket.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return  # e.g. out of file descriptors: the next turn tries again
            sock.setblocking(False)
            if len(self._incoming) >= MAX_INCOMING:  # keep room for a newcomer: the oldest arrival goes
                oldest = min(self._incoming.values(), key=lambda c: c.deadline_s)
                self._refuse(sel, oldest, 503, f"dropped: the oldest of {MAX_INCOMING} requests still arriving")
            c = _Incoming(sock, address, time.monotonic())
            self._incoming[sock.fileno()] = c
            sel.register(sock, selectors.EVENT_READ, c)

    def _receive(self, sel, c: _Incoming) -> None:
        try:
            data = c.sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            return self._close(sel, c)
        if not data:  # the client sent all it will: what there is gets its answer (or nothing, if nothing came)
            return self._dispatch(sel, c) if c.data else self._close(sel, c)
        c.data += data
        if c.request_end is None:
            head_end = _head_end(c.data)
            if head_end < 0:
                if len(c.data) > MAX_HEAD_BYTES:
                    self._dispatch(sel, c)  # the handler reads on (within the deadline) and says what is too long
                return
            body_bytes, expects_continue = _body_length(bytes(c.data[:head_end]))
            c.request_end = head_end + body_bytes
            if expects_continue and len(c.data) < c.request_end:
                _send_now(c.sock, b"HTTP/1.1 100 Continue\r\n\r\n")
                c.continued = True
        if len(c.data) >= c.request_end:
            self._dispatch(sel, c)

    def _expire(self, sel, now_s: float) -> None:
        for c in [c for c in self._incoming.values() if now_s >= c.deadline_s]:
            if c.data:  # RFC 9110 section 15.5.9
                self._refuse(sel, c, 408, f"the request did not arrive in whole within {REQUEST_DEADLINE_S:g} s")
            else:
                self._close(sel, c)  # a connection that never said anything: closed without a word

    def _dispatch(self, sel, c: _Incoming) -> None:
        self._forget(sel, c)
        streams = _request_path(c.data) == "/api/stream"
        pool = self._streams if streams else self._requests
        if not pool.acquire(blocking=False):
            what = f"{self.max_streams} page streams" if streams else f"{self.max_clients} requests in service"
            _send_now(c.sock, _refusal(503, f"qtsd live is serving {what} already; try again later",
                                       {"Retry-After": "5"}))
            c.sock.close()
            return
        try:
            threading.Thread(target=self._serve, args=(c, pool), daemon=True).start()
        except BaseException:
            pool.release()
            c.sock.close()
            raise

    def _serve(self, c: _Incoming, pool: threading.BoundedSemaphore) -> None:
        try:
            c.sock.setblocking(True)
            Handler(c.sock, c.address, self, c)
        except OSError:
            pass  # the client went away, or stopped reading for SOCKET_TIMEOUT_S
        except Exception as e:  # a bug in a route must not end the server, nor print a traceback
            print(f"qtsd live: error serving {c.address[0]}: {e!r}", file=sys.stderr, flush=True)
        finally:
            pool.release()
            self.shutdown_request(c.sock)

    def _refuse(self, sel, c: _Incoming, code: int, why: str) -> None:
        _send_now(c.sock, _refusal(code, why))
        self._close(sel, c)

    def _forget(self, sel, c: _Incoming) -> None:
        self._incoming.pop(c.sock.fileno(), None)
        try:
            sel.unregister(c.sock)
        except (KeyError, ValueError):
            pass

    def _close(self, sel, c: _Incoming) -> None:
        self._forget(sel, c)
        c.sock.close()


def _head_end(data: bytearray) -> int:
    """Where the request's head ends (after its empty line; the stdlib takes a bare LF too), or -1."""
    ends = [i + len(sep) for sep in (b"\r\n\r\n", b"\n\n") if (i := data.find(sep)) >= 0]
    return min(ends, default=-1)


def _body_length(head: bytes) -> tuple[int, bool]:
    """The body a POST announces (0 if none, or none the handler would read), and whether it awaits 100."""
    lines = head.split(b"\n")
    request_line = lines[0].split()
    if not request_line or request_line[0] != b"POST":
        return 0, False
    length, expects = 0, False
    for line in lines[1:]:
        name, _, value = line.partition(b":")
        name, value = name.strip().lower(), value.strip()
        if name == b"content-length":
            try:
                length = int(value)
            except ValueError:
                length = 0
        elif name == b"expect":
            expects = value.lower() == b"100-continue" and request_line[-1] == b"HTTP/1.1"
    return (length if 0 < length <= MAX_BODY_BYTES else 0), expects


def _request_path(data: bytearray) -> str:
    line = bytes(data[:data.find(b"\n")]).split()
    return line[1].split(b"?", 1)[0].decode("latin-1") if len(line) >= 2 and line[0] in (b"GET", b"HEAD") else ""


def _refusal(code: int, why: str, extra: dict | None = None) -> bytes:
    body = orjson.dumps({"ok": False, "error": why})
    head = [f"HTTP/1.0 {code} {HTTPStatus(code).phrase}", "Content-Type: application/json",
            f"Content-Length: {len(body)}", "Connection: close", *(f"{k}: {v}" for k, v in (extra or {}).items())]
    return "\r\n".join(head).encode() + b"\r\n\r\n" + body


def _send_now(sock: socket.socket, data: bytes) -> None:
    """Best effort, never blocking: a client turned away is told why if its buffer has room."""
    try:
        sock.send(data)
    except OSError:
        pass


class _RequestBytes(io.RawIOBase):
    """What the handler reads: the bytes the gate already has, then the socket, all by the request's deadline
    (a client that drips a byte at a time gets no more time than one that sends nothing)."""

    def __init__(self, sock: socket.socket, prefix: bytes, deadline_s: float):
        self._sock, self._prefix, self._deadline_s = sock, bytearray(prefix), deadline_s

    def readable(self) -> bool:
        return True

    def readinto(self, buffer) -> int:
        if self._prefix:
            n = min(len(buffer), len(self._prefix))
            buffer[:n] = self._prefix[:n]
            del self._prefix[:n]
            return n
        left_s = self._deadline_s - time.monotonic()
        if left_s <= 0:
            raise TimeoutError(f"the request did not arrive in whole within {REQUEST_DEADLINE_S:g} s")
        self._sock.settimeout(min(left_s, SOCKET_TIMEOUT_S))
        try:
            return self._sock.recv_into(buffer)
        finally:
            self._sock.settimeout(SOCKET_TIMEOUT_S)


class Handler(BaseHTTPRequestHandler):
    """One HTTP request of ``qtsd live``: the page, its stream, /metrics and the control posts."""

    server: LiveHTTPServer
    timeout = SOCKET_TIMEOUT_S

    def __init__(self, request, client_address, server, incoming: _Incoming | None = None):
        self.incoming = incoming
        super().__init__(request, client_address, server)

    def setup(self) -> None:
        super().setup()
        self.rfile.close()  # the stdlib's reader of the socket; ours starts with what the gate has read
        c = self.incoming
        prefix, deadline_s = (bytes(c.data), c.deadline_s) if c else (b"", time.monotonic() + REQUEST_DEADLINE_S)
        self.rfile = io.BufferedReader(_RequestBytes(self.connection, prefix, deadline_s))

    def handle_expect_100(self) -> bool:
        if self.incoming is not None and self.incoming.continued:
            return True  # the gate has sent it
        return super().handle_expect_100()

    def version_string(self) -> str:
        return "qtsd-live"

    def log_message(self, format, *args):  # noqa: A002 (the stdlib's name)
        pass  # no line per request: a page polls; errors are answered, not logged

    def _send(self, code: int, body: bytes, kind: str, extra: dict | None = None) -> None:
        self.send_response(code)
        self.send_header("Content-Type", kind)
        self.send_header("Content-Length", str(len(body)))
        for k, v in {**SECURITY_HEADERS, **(extra or {})}.items():
            self.send_header(k, v)
        self.end_headers()
        if self.command != "HEAD":
            self.wfile.write(body)

    def _json(self, code: int, value, extra: dict | None = None) -> None:
        self._send(code, orjson.dumps(value), "application/json", extra)

    def _error(self, code: int, why: str) -> None:
        self._json(code, {"ok": False, "error": why})

    def send_error(self, code, message=None, explain=None):
        """The stdlib's own refusals (a malformed request line, a header too long) as one JSON line too."""
        self.close_connection = True
        if self.request_version == "HTTP/0.9":  # a request line that did not parse: still answer with a status
            self.request_version = "HTTP/1.0"
        try:
            self._error(code, message or self.responses.get(code, ("error",))[0])
        except OSError:
            pass

    def parse_request(self) -> bool:
        if not super().parse_request():
            return False
        if self.request_version == "HTTP/0.9":  # "GET /path" alone: a reply without a status line
            self.send_error(400, "a request line needs its HTTP version (HTTP/1.0 or HTTP/1.1)")
            return False
        refused = self.server.hosts.refusal(self.headers.get("Host"), self.headers.get("Origin"),
                                            self.request_version)
        if refused is not None:  # before any route: a rebound name or a foreign page sees nothing
            self.send_error(*refused)
            return False
        return True

    def _path(self) -> str:
        return self.path.split("?", 1)[0]

    def do_GET(self):  # noqa: N802 (the stdlib's name)
        path = self._path()
        if path in self.server.page:
            body, kind = self.server.page[path]
            self._send(200, body, kind)
        elif path == "/api/state":
            self._json(200, self.server.state.snapshot())
        elif path == "/metrics":
            from prometheus_client.exposition import CONTENT_TYPE_LATEST

            self._send(200, render(self.server.registry), CONTENT_TYPE_LATEST)
        elif path == "/api/stream":
            self._stream()
        else:
            self._error(404, f"no such page: {path[:100]}")

    def do_POST(self):  # noqa: N802
        path = self._path()
        if path != "/api/control":
            self._error(404 if path not in (*self.server.page, "/api/state", "/metrics", "/api/stream") else 405,
                        f"POST {path[:100]}: only /api/control takes a POST")
            return
        control = self.server.control
        if control is None:
            self._error(403, "this qtsd live is read-only: start it with --allow-control to change the plant")
            return
        if not self._authorised(control):
            return
        try:
            length = int(self.headers.get("Content-Length", ""))
        except ValueError:
            self._error(400, "a control request needs a Content-Length")
            return
        if not 0 < length <= MAX_BODY_BYTES:
            self._error(400 if length <= 0 else 413, f"a control request is 1 to {MAX_BODY_BYTES} bytes, not {length}")
            return
        try:
            message = orjson.loads(self.rfile.read(length))
        except orjson.JSONDecodeError as e:
            self._error(400, f"the request is not JSON: {e}")
            return
        if not isinstance(message, dict) or message.get("cmd") not in CONTROL_COMMANDS:
            self._error(400, f"the request must be a JSON object whose cmd is one of {', '.join(CONTROL_COMMANDS)}")
            return
        try:
            reply = control.forward(message)
        except QtsdError as e:
            self._error(502, f"the daemon cannot be reached: {e}")
            return
        if not isinstance(reply, dict) or "ok" not in reply:
            self._error(502, "the daemon's reply is not what qtsd ctl expects")
            return
        # a refusal keeps the daemon's own reason, as qtsd ctl prints it
        self._json(200 if reply["ok"] else 409, reply)

    def _authorised(self, control: Control) -> bool:
        """The token, answered as RFC 6750 section 3 says (401 with WWW-Authenticate, 400 for a malformed
        header); while a sender is backed off, 429 (RFC 6585 section 4) and its token is not looked at."""
        client = self.client_address[0]
        wait_s = control.backoff.wait_s(client, time.monotonic())
        if wait_s > 0:
            self._json(429, {"ok": False, "error": f"too many wrong tokens from {client}: wait {wait_s:.1f} s"},
                       {"Retry-After": str(max(1, round(wait_s + 0.5)))})
            return False
        header = self.headers.get("Authorization")
        if header is not None and bearer_token(header) is None:
            self._json(400, {"ok": False, "error": "the Authorization header must be 'Bearer TOKEN' (RFC 6750)"},
                       {"WWW-Authenticate": 'Bearer realm="qtsd live", error="invalid_request"'})
            return False
        if header is None:  # no attempt, no back-off: the page before a token is typed
            self._json(401, {"ok": False, "error": "no token: send Authorization: Bearer TOKEN, from the token file"},
                       {"WWW-Authenticate": 'Bearer realm="qtsd live"'})
            return False
        if not control.authorised(header):
            waited_s = control.backoff.failed(client, time.monotonic())
            self._json(401, {"ok": False, "error": f"wrong token; the next one from {client} is looked at in "
                                                   f"{waited_s:g} s"},
                       {"WWW-Authenticate": 'Bearer realm="qtsd live", error="invalid_token"'})
            return False
        control.backoff.succeeded(client)
        return True

    def _stream(self) -> None:
        state = self.server.state
        sub = state.subscribe()
        try:
            self.send_response(200)
            self.send_header("Content-Type", "text/event-stream")
            for k, v in SECURITY_HEADERS.items():
                self.send_header(k, v)
            self.end_headers()
            self.close_connection = True
            self._event("fresh", state.freshness())
            while not self.server.stopping.is_set() and not sub.dropped:
                try:
                    kind, payload = sub.queue.get(timeout=HEARTBEAT_S)
                except queue.Empty:
                    self._event("fresh", state.freshness())
                    continue
                self._event(kind, payload)
                if kind == "cycle":
                    self._event("fresh", state.freshness())
        except OSError:
            pass  # the page went away, or stopped reading for SOCKET_TIMEOUT_S
        finally:
            state.unsubscribe(sub)

    def _event(self, kind: str, payload) -> None:
        self.wfile.write(b"event: " + kind.encode() + b"\ndata: " + orjson.dumps(payload) + b"\n\n")
        self.wfile.flush()
