"""The operator's control socket: a Unix stream socket speaking line-delimited JSON.

One request per line, one reply per line: ``{"cmd": "status"}`` ->
``{"ok": true, ...}`` or ``{"ok": false, "error": "..."}``. Everything is
non-blocking and served by the loop between cycles, within a time budget
that ends before the next cycle's deadline: requests left over wait for the
next turn. So a client that connects and stalls, sends garbage, floods
requests or never reads its replies cannot delay a cycle: it is answered
with an error, and dropped when it exceeds a bound.
"""

from __future__ import annotations

import grp
import json
import math
import os
import selectors
import socket
import stat
import time
from pathlib import Path
from typing import Callable

from qtsd.errors import QtsdError

MAX_PENDING_REPLY_BYTES = 256 * 1024  # a client that does not read its replies is dropped beyond this
REQUEST_TIMEOUT_S = 5.0  # an incomplete request older than this is dropped (a slow drip holds no slot)
MAX_NESTING = 8  # the deepest request (experiment > steps > step > flows) is 4 levels


class _Client:
    def __init__(self, sock: socket.socket, now: float):
        self.sock = sock
        self.inbox = bytearray()
        self.outbox = bytearray()
        self.last_active = now
        self.request_started: float | None = None  # when the incomplete request in the inbox began
        self.closing = False  # close once the outbox is sent

    @property
    def idle(self) -> bool:
        """No complete request in hand and nothing left to send: dropping it loses no reply."""
        return not self.outbox and not self.closing and b"\n" not in self.inbox


class ControlServer:
    """The daemon's control socket: bounded, non-blocking clients, served from the loop's waits."""

    def __init__(self, path: str | Path, mode: str, group: str | None, max_request_bytes: int, max_clients: int,
                 idle_s: float, handle: Callable[[dict], dict], selector: selectors.BaseSelector,
                 log: Callable[..., None]):
        self.path = Path(path)
        self.max_request_bytes = max_request_bytes
        self.max_clients = max_clients
        self.idle_s = idle_s
        self._handle = handle
        self._sel = selector
        self._log = log
        self._clients: dict[int, _Client] = {}
        self._backlog: set[_Client] = set()  # clients with complete requests not yet answered
        self._until = float("inf")
        self._sock = self._bind(mode, group)
        self._sel.register(self._sock, selectors.EVENT_READ, self._accept)

    def _bind(self, mode: str, group: str | None) -> socket.socket:
        path = self.path
        if path.exists() or path.is_symlink():
            if not stat.S_ISSOCK(path.lstat().st_mode):
                raise QtsdError(f"control socket {path}: exists and is not a socket; refusing to replace it")
            probe = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            try:
                probe.connect(str(path))
                raise QtsdError(f"control socket {path}: another qtsd is already serving it")
            except (ConnectionRefusedError, FileNotFoundError):
                path.unlink()  # stale, left by a process that died
            finally:
                probe.close()
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM | socket.SOCK_CLOEXEC)
            old_umask = os.umask(0o177)  # never visible with wider permissions than asked, even for an instant
            try:
                sock.bind(str(path))
            finally:
                os.umask(old_umask)
            if group is not None:
                os.chown(path, -1, grp.getgrnam(group).gr_gid)
            os.chmod(path, int(mode, 8))
            sock.listen(16)
            sock.setblocking(False)
        except KeyError:
            raise QtsdError(f"control socket {path}: service.socket_group {group!r} is not a group on this machine") from None
        except OSError as e:
            raise QtsdError(f"control socket {path}: {e.strerror or e}") from None
        return sock

    # -- served by the loop ------------------------------------------------

    def _accept(self, now: float) -> None:
        try:
            sock, _ = self._sock.accept()
        except (BlockingIOError, InterruptedError):
            return
        sock.setblocking(False)
        if len(self._clients) >= self.max_clients:
            # Keep a slot for a newcomer (an operator's `qtsd ctl`): drop the least recently active idle client.
            # Else sixteen clients dripping a byte every few seconds lock every operator out.
            idle = [c for c in self._clients.values() if c.idle]
            if not idle:
                _send_error(sock, f"too many clients (max {self.max_clients}), each with a request in hand")
                sock.close()
                return
            oldest = min(idle, key=lambda c: c.last_active)
            _send_error(oldest.sock, f"dropped: the least recently active of {self.max_clients} clients, "
                                     "to make room for a new one")
            self._drop(oldest)
        client = _Client(sock, now)
        self._clients[sock.fileno()] = client
        self._sel.register(sock, selectors.EVENT_READ, lambda t, c=client: self._service(c, t))

    def _service(self, c: _Client, now: float) -> None:
        if c.inbox.find(b"\n") < 0:  # read more only once the requests already in hand are answered
            try:
                data = c.sock.recv(self.max_request_bytes + 1)
            except (BlockingIOError, InterruptedError):
                data = None
            except OSError:
                return self._drop(c)
            if data == b"":
                return self._drop(c)
            if data:
                c.last_active = now
                if not c.inbox:
                    c.request_started = now
                c.inbox += data
        if not self._answer_some(c):
            return
        self._flush(c)

    def _answer_some(self, c: _Client) -> bool:
        """Answer the complete requests in hand until the loop's time is up; False if c was dropped."""
        while not c.closing and time.monotonic() < self._until:
            end = c.inbox.find(b"\n")
            if end < 0:
                break
            line = bytes(c.inbox[:end])
            del c.inbox[:end + 1]
            c.request_started = c.last_active  # what is left came with the last read
            c.outbox += _reply_bytes(self._answer(line))
            if len(c.outbox) > MAX_PENDING_REPLY_BYTES:  # it sends and does not read: a flood
                self._drop(c)
                return False
        if c.inbox.find(b"\n") < 0 and len(c.inbox) > self.max_request_bytes:
            c.outbox += _reply_bytes({"ok": False, "error": f"request longer than {self.max_request_bytes} bytes"})
            c.inbox.clear()
            c.closing = True
        if c.inbox.find(b"\n") >= 0 and not c.closing:
            self._backlog.add(c)
        else:
            self._backlog.discard(c)
        return True

    @property
    def busy(self) -> bool:
        """Requests in hand that the time budget left unanswered: the loop should come back soon."""
        return bool(self._backlog)

    def serve_until(self, until: float) -> None:
        """Answer requests only until ``until`` (monotonic s): the next cycle's deadline comes first."""
        self._until = until

    def work(self, now: float) -> None:
        """Go on with the requests that a previous turn left unanswered."""
        for c in list(self._backlog):
            if c.sock.fileno() in self._clients:
                self._service(c, now)
            else:
                self._backlog.discard(c)

    def _answer(self, line: bytes) -> dict:
        if len(line) > self.max_request_bytes:
            return {"ok": False, "error": f"request longer than {self.max_request_bytes} bytes"}
        try:
            request = json.loads(line, parse_constant=_refuse_constant)
        except RecursionError:  # Python's parser gives up near 1000 levels (a dropped connection before)
            return {"ok": False, "error": f"request nested too deeply (a request is at most {MAX_NESTING} levels)"}
        except ValueError as e:  # not UTF-8, not JSON, NaN/Infinity, an integer of more than 4300 digits
            why = "a number of more than 4300 digits" if "digits" in str(e) else str(e)
            return {"ok": False, "error": f"not a JSON request: {why}"[:300]}
        if _deeper_than(request, MAX_NESTING):
            return {"ok": False, "error": f"request nested deeper than {MAX_NESTING} levels"}
        if not isinstance(request, dict):
            return {"ok": False, "error": "a request is a JSON object, e.g. {\"cmd\": \"status\"}"}
        try:
            return self._handle(request)
        except Exception as e:  # a bug in one command must never reach the loop
            self._log("control_error", error=repr(e))
            return {"ok": False, "error": f"internal error: {e!r}"}

    def _flush(self, c: _Client) -> None:
        if c.outbox:
            try:
                sent = c.sock.send(c.outbox)
                del c.outbox[:sent]
            except (BlockingIOError, InterruptedError):
                pass
            except OSError:
                return self._drop(c)
        if len(c.outbox) > MAX_PENDING_REPLY_BYTES or (c.closing and not c.outbox):
            return self._drop(c)
        events = selectors.EVENT_READ | (selectors.EVENT_WRITE if c.outbox else 0)
        self._sel.modify(c.sock, events, lambda t, cl=c: self._service(cl, t))

    def sweep(self, now: float) -> None:
        """Drop clients that have been silent too long (a stalled client holds nothing, but a slot),
        and requests that have not ended within REQUEST_TIMEOUT_S however often they drip."""
        for c in list(self._clients.values()):
            if now - c.last_active > self.idle_s:
                self._drop(c)
            elif c.inbox and b"\n" not in c.inbox and not c.closing and now - c.request_started > REQUEST_TIMEOUT_S:
                c.inbox.clear()
                c.outbox += _reply_bytes({"ok": False, "error": f"incomplete request: no end of line within "
                                                               f"{REQUEST_TIMEOUT_S:g} s"})
                c.closing = True
                self._flush(c)

    def drop(self, sock) -> None:
        """Drop the client on ``sock`` (after an error serving it); the listening socket stays."""
        client = self._clients.get(sock.fileno()) if hasattr(sock, "fileno") else None
        if client is not None:
            self._drop(client)

    def _drop(self, c: _Client) -> None:
        self._backlog.discard(c)
        self._clients.pop(c.sock.fileno(), None)
        try:
            self._sel.unregister(c.sock)
        except (KeyError, ValueError):
            pass
        c.sock.close()

    def close(self) -> None:
        for c in list(self._clients.values()):
            self._drop(c)
        try:
            self._sel.unregister(self._sock)
        except (KeyError, ValueError):
            pass
        self._sock.close()
        try:
            self.path.unlink()
        except FileNotFoundError:
            pass


def _send_error(sock: socket.socket, error: str) -> None:
    """Best effort, never blocking: a client being turned away gets told why if its buffer has room."""
    try:
        sock.send(_reply_bytes({"ok": False, "error": error}))
    except OSError:
        pass


def _refuse_constant(name: str):
    # RFC 8259 section 6: Infinity and NaN are not permitted; Python's json accepts them unless told not to
    raise ValueError(f"{name} is not a JSON number (RFC 8259 has no NaN or Infinity)")


def _deeper_than(value, limit: int) -> bool:
    stack = [(value, 1)]
    while stack:
        v, depth = stack.pop()
        if isinstance(v, (dict, list)):
            if depth > limit:
                return True
            stack.extend((x, depth + 1) for x in (v.values() if isinstance(v, dict) else v))
    return False


def _json_safe(value):
    """NaN and infinities (a failed channel) as null: JSON has no NaN, and a reply must always encode."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    return value


def _reply_bytes(reply: dict) -> bytes:
    return json.dumps(_json_safe(reply), allow_nan=False, default=str).encode() + b"\n"


def _not_a_socket(path: Path) -> str | None:
    """What ``path`` is when it is a file but not a socket ("a regular file", ...), else None."""
    try:
        mode = path.stat().st_mode
    except OSError:
        return None
    if stat.S_ISSOCK(mode):
        return None
    return "a directory" if stat.S_ISDIR(mode) else "a regular file" if stat.S_ISREG(mode) else "a special file"


def request(path: str | Path, message: dict, timeout_s: float = 5.0) -> dict:
    """Client side (qtsd ctl): send one request, wait for its reply."""
    if str(path) == "":
        raise QtsdError("the control socket path is empty")
    path = Path(path)
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    sock.settimeout(timeout_s)
    try:
        sock.connect(str(path))
        sock.sendall(json.dumps(message).encode() + b"\n")
        data = b""
        deadline = time.monotonic() + timeout_s
        while not data.endswith(b"\n"):
            chunk = sock.recv(65536)
            if not chunk:
                break
            data += chunk
            if time.monotonic() > deadline:
                raise TimeoutError
    except FileNotFoundError:
        raise QtsdError(f"{path}: no control socket (is qtsd running? is service.socket_path right?)") from None
    except ConnectionRefusedError:
        what = _not_a_socket(path)  # connect(2) to a file that is not a socket is refused too
        if what:
            raise QtsdError(f"{path}: is {what}, not a socket (is --socket / service.socket_path right?)") from None
        raise QtsdError(f"{path}: nobody is listening (qtsd is not running)") from None
    except PermissionError:
        raise QtsdError(f"{path}: permission denied (are you in the socket's group?)") from None
    except (TimeoutError, socket.timeout):
        raise QtsdError(f"{path}: no reply within {timeout_s:g} s") from None
    except OSError as e:
        raise QtsdError(f"{path}: {e.strerror or e}") from None
    finally:
        sock.close()
    try:
        return json.loads(data)
    except json.JSONDecodeError:
        raise QtsdError(f"{path}: the daemon's reply is not JSON: {data[:200]!r}") from None
