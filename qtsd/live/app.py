"""`qtsd live`: the follower, the Foxglove server and the HTTP server in one process, until SIGTERM.

The follower runs in the main thread and polls the log every ``POLL_S``; the
HTTP server has its gate thread and its two bounded pools; the Foxglove
server the SDK's. Binding is loopback unless ``--allow-remote`` says
otherwise (with a warning); the names the HTTP side answers are the
loopback ones and ``--allow-host``'s. The control token is one that
``--new-token`` made (qtsd.live.guard), in a file that no other user may
read or write, since whoever reads it can operate the plant.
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
from qtsd.live.guard import allowed_host_name, is_generated_token, is_loopback, new_token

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


def _mode_refusal(mode: int) -> str | None:
    """What a token file's mode lets others do, in words, or None if only its owner may change it and only
    its owner and group read it (the operators' group types the token into the page)."""
    wrongs = []
    others = [what for bit, what in ((0o004, "read"), (0o002, "write"), (0o001, "execute")) if mode & bit]
    if others:
        wrongs.append(f"lets every other user {' and '.join(others)} it")
    if mode & 0o020:
        wrongs.append("lets its group write it")
    if not wrongs:
        return None
    return f"mode {mode:04o} {', and '.join(wrongs)}"


def read_token(path: str) -> str:
    """The control token; QtsdError for a file others may read or write (it lets its reader operate the plant)
    or a token that ``qtsd live --new-token`` did not make."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
    except OSError as e:
        raise QtsdError(f"--token-file {path}: cannot read: {e.strerror or e}") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise QtsdError(f"--token-file {path}: not a regular file")
        wrong = _mode_refusal(stat.S_IMODE(st.st_mode))
        if wrong:
            raise QtsdError(f"--token-file {path}: {wrong}; it may be read by its owner and the operators' group "
                            "only, and written by its owner only (chmod 0640, chgrp qtsd-operators)")
        data = os.read(fd, MAX_TOKEN_BYTES + 1)
    finally:
        os.close(fd)
    if len(data) > MAX_TOKEN_BYTES:
        raise QtsdError(f"--token-file {path}: longer than {MAX_TOKEN_BYTES} bytes")
    try:
        token = data.decode().strip()
    except UnicodeDecodeError:
        raise QtsdError(f"--token-file {path}: not text") from None
    if not is_generated_token(token):
        raise QtsdError(f"--token-file {path}: not a token made by qtsd live --new-token FILE (256 random bits, "
                        "with a check); a hand-made one is refused, however long")
    return token


def write_new_token(path: str) -> int:
    """``qtsd live --new-token FILE``: a new token in a new file of mode 0600; an existing file is kept."""
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC, 0o600)
    except FileExistsError:
        raise QtsdError(f"--new-token {path}: exists; remove it first to replace the token") from None
    except OSError as e:
        raise QtsdError(f"--new-token {path}: cannot create: {e.strerror or e}") from None
    try:
        os.fchmod(fd, 0o600)  # exactly, whatever the umask
        os.write(fd, (new_token() + "\n").encode())
        os.fsync(fd)
    finally:
        os.close(fd)
    print(f"qtsd live: a new token in {path} (mode 0600); give it to the operators' group: "
          f"chgrp qtsd-operators {path} && chmod 0640 {path}", flush=True)
    return 0


def _is_address(host: str) -> bool:
    try:
        ipaddress.ip_address(host)
        return True
    except ValueError:
        return False


def allowed_hosts(names: list[str] | None) -> tuple[str, ...]:
    out = []
    for name in names or []:
        try:
            out.append(allowed_host_name(name))
        except ValueError as e:
            raise QtsdError(f"--allow-host {name!r}: {e}") from None
    return tuple(out)


def _addresses(args):
    """(ws_host, ws_port, http_host, http_port, the Host names answered): loopback unless --allow-remote."""
    from qtsd.live.guard import HostPolicy

    ws_host, ws_port = parse_address(args.listen, "--listen")
    http_host, http_port = parse_address(args.http, "--http")
    # the address it binds is a name it answers too, if it is an address: a literal address cannot be rebound
    bound = (http_host,) if http_host != "localhost" and _is_address(http_host) else ()
    hosts = HostPolicy(allowed_hosts(args.allow_host) + bound)
    for option, host in (("--listen", ws_host), ("--http", http_host)):
        if not is_loopback(host):
            if not args.allow_remote:
                raise QtsdError(f"{option} {host}: not a loopback address; add --allow-remote to serve other "
                                "machines (anyone who reaches it sees the plant)")
            print(f"qtsd live: warning: {option} {host} serves other machines, not only this one", file=sys.stderr)
    return ws_host, ws_port, http_host, http_port, hosts


def _control(args):
    """The page's control of the daemon (--allow-control, with its token), or None: read-only."""
    from qtsd.live.http import Control

    if args.allow_control:
        if not args.token_file:
            raise QtsdError("--allow-control needs --token-file FILE (readable by the operators' group only)")
        from qtsd import DEFAULT_SOCKET_PATH as DEFAULT_SOCKET

        socket_path = args.socket or os.environ.get("QTSD_SOCKET") or DEFAULT_SOCKET
        return Control(read_token(args.token_file), socket_path)
    if args.token_file:
        raise QtsdError("--token-file goes with --allow-control")
    return None


def _check_log(args) -> None:
    if args.log_dir is None and args.log is None:
        raise QtsdError("give the daemon's log: --log-dir DIR (its recorder.directory) or --log FILE")
    # Not refused: the live view may start before the daemon's first run makes the directory; but a wrong
    # path would wait for ever in silence, so it says so here and on the page (the follower's status).
    if args.log_dir is not None and not Path(args.log_dir).exists():
        print(f"qtsd live: warning: --log-dir {args.log_dir} does not exist (yet); waiting for the daemon to make "
              "it (is the path its recorder.directory?)", file=sys.stderr, flush=True)
    for given in (args.log_dir, args.log):
        if given is not None and Path(given).exists() and not os.access(given, os.R_OK):
            raise QtsdError(f"{given}: cannot be read by this user")


def _follow_until_stopped(follower) -> None:
    """Poll the log every POLL_S until SIGTERM or SIGINT."""
    stop = threading.Event()
    previous = {sig: signal.signal(sig, lambda *_: stop.set()) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        while not stop.is_set():
            started = time.monotonic()
            follower.poll()
            stop.wait(max(0.0, POLL_S - (time.monotonic() - started)))
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def run_live(args) -> int:
    from qtsd.live.follow import LogFollower
    from qtsd.live.foxglove import FoxgloveLive
    from qtsd.live.http import LiveHTTPServer
    from qtsd.live.metrics import make_registry
    from qtsd.live.state import LiveState

    if args.new_token:
        return write_new_token(args.new_token)
    ws_host, ws_port, http_host, http_port, hosts = _addresses(args)
    control = _control(args)
    _check_log(args)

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
        http = LiveHTTPServer((http_host, http_port), state, make_registry(state), control, args.max_clients,
                              max_streams=args.max_streams, hosts=hosts)
    except OSError as e:
        foxglove.close()
        raise QtsdError(f"--http {args.http}: cannot serve there: {e.strerror or e}") from None
    threading.Thread(target=http.serve_forever, kwargs={"poll_interval": 0.25}, name="http", daemon=True).start()
    host = f"[{http_host}]" if ":" in http_host else http_host
    print(f"qtsd live: page http://{host}:{http.server_address[1]}/ metrics http://{host}:{http.server_address[1]}"
          f"/metrics Foxglove ws://{ws_host}:{foxglove.port} following {args.log_dir or args.log}"
          f"{' (control allowed)' if control else ' (read-only)'}", flush=True)
    try:
        _follow_until_stopped(follower)
    finally:
        http.stopping.set()
        http.shutdown()
        http.server_close()
        foxglove.close()
        follower.close()
    return 0
