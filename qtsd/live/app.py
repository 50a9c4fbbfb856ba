"""`qtsd live`: the follower, the Foxglove server and the HTTP server in one process, until SIGTERM.

The follower runs in the main thread and polls the log every ``POLL_S``; the
HTTP server has its threads; the Foxglove server the SDK's. Binding is
loopback unless ``--allow-remote`` says otherwise (with a warning); a token
file that others can read is refused, since whoever reads it can operate
the plant.
"""

from __future__ import annotations

import ipaddress
import os
import signal
import stat
import sys
import threading
import time
from pathlib import Path

from qtsd.errors import QtsdError

POLL_S = 0.05  # how often the log is looked at: a cycle reaches the clients within about this
MAX_TOKEN_BYTES = 4096


def parse_address(text: str, option: str) -> tuple[str, int]:
    """``HOST:PORT`` (``[::1]:8080`` for IPv6) as (host, port); QtsdError naming the option."""
    host, sep, port = text.rpartition(":")
    host = host.removeprefix("[").removesuffix("]")
    if not sep or not host:
        raise QtsdError(f"{option} {text!r}: give HOST:PORT, e.g. 127.0.0.1:8080")
    try:
        number = int(port)
    except ValueError:
        raise QtsdError(f"{option} {text!r}: the port {port!r} is not a number") from None
    if not 0 <= number <= 65535:
        raise QtsdError(f"{option} {text!r}: the port must be 0 to 65535")
    return host, number


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False  # a host name: it may resolve to anything


def read_token(path: str) -> str:
    """The control token; QtsdError for a file others may read or write (it lets its reader operate the plant)."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
    except OSError as e:
        raise QtsdError(f"--token-file {path}: cannot read: {e.strerror or e}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise QtsdError(f"--token-file {path}: not a regular file")
        if st.st_mode & 0o007:
            raise QtsdError(f"--token-file {path}: mode {stat.S_IMODE(st.st_mode):04o} lets every user read it; "
                            "make it readable by the operators' group only (chmod 0640, chgrp qtsd-operators)")
        data = os.read(fd, MAX_TOKEN_BYTES + 1)
    finally:
        os.close(fd)
    if len(data) > MAX_TOKEN_BYTES:
        raise QtsdError(f"--token-file {path}: longer than {MAX_TOKEN_BYTES} bytes")
    try:
        token = data.decode().strip()
    except UnicodeDecodeError:
        raise QtsdError(f"--token-file {path}: not text") from None
    if len(token) < 16 or any(c.isspace() for c in token):
        raise QtsdError(f"--token-file {path}: the token must be one word of at least 16 characters")
    return token


def run_live(args) -> int:
    from qtsd.live.follow import LogFollower
    from qtsd.live.foxglove import FoxgloveLive
    from qtsd.live.http import Control, LiveHTTPServer
    from qtsd.live.metrics import make_registry
    from qtsd.live.state import LiveState

    ws_host, ws_port = parse_address(args.listen, "--listen")
    http_host, http_port = parse_address(args.http, "--http")
    for option, host in (("--listen", ws_host), ("--http", http_host)):
        if not is_loopback(host):
            if not args.allow_remote:
                raise QtsdError(f"{option} {host}: not a loopback address; add --allow-remote to serve other "
                                "machines (anyone who reaches it sees the plant)")
            print(f"qtsd live: warning: {option} {host} serves other machines, not only this one", file=sys.stderr)
    control = None
    if args.allow_control:
        if not args.token_file:
            raise QtsdError("--allow-control needs --token-file FILE (readable by the operators' group only)")
        from qtsd.cli.ctl import DEFAULT_SOCKET

        socket_path = args.socket or os.environ.get("QTSD_SOCKET") or DEFAULT_SOCKET
        control = Control(read_token(args.token_file), socket_path)
    elif args.token_file:
        raise QtsdError("--token-file goes with --allow-control")
    if args.log_dir is None and args.log is None:
        raise QtsdError("give the daemon's log: --log-dir DIR (its recorder.directory) or --log FILE")
    for given in (args.log_dir, args.log):
        if given is not None and Path(given).exists() and not os.access(given, os.R_OK):
            raise QtsdError(f"{given}: cannot be read by this user")

    state = LiveState(control=control is not None)
    foxglove = FoxgloveLive(ws_host, ws_port)

    def on_file(f):
        state.on_file(f)
        foxglove.on_file(f)

    def on_message(m):
        state.on_message(m)
        foxglove.on_message(m)

    follower = LogFollower(log_dir=args.log_dir, log_file=args.log, on_file=on_file, on_message=on_message,
                           on_note=state.note)
    try:
        http = LiveHTTPServer((http_host, http_port), state, make_registry(state), control, args.max_clients)
    except OSError as e:
        foxglove.close()
        raise QtsdError(f"--http {args.http}: cannot serve there: {e.strerror or e}") from None
    threading.Thread(target=http.serve_forever, kwargs={"poll_interval": 0.25}, name="http", daemon=True).start()
    host = f"[{http_host}]" if ":" in http_host else http_host
    print(f"qtsd live: page http://{host}:{http.server_address[1]}/ metrics http://{host}:{http.server_address[1]}"
          f"/metrics Foxglove ws://{ws_host}:{foxglove.port} following {args.log_dir or args.log}"
          f"{' (control allowed)' if control else ' (read-only)'}", flush=True)

    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        while not stop.is_set():
            started = time.monotonic()
            follower.poll()
            stop.wait(max(0.0, POLL_S - (time.monotonic() - started)))
    finally:
        http.stopping.set()
        http.shutdown()
        http.server_close()
        foxglove.close()
        follower.close()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    return 0
