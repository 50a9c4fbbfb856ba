"""`python -m qtsd.cli ...` forked from an interpreter that has already imported qtsd, for the tests.

Most of a `qtsd` subprocess's start is imports (numpy, scipy, pydantic, PIQP, mcap: 1-2 s on the 2-core
machine); the slow lane starts hundreds of them. So a test session starts one interpreter that imports
qtsd's commands once (the "warm" interpreter, ``python tests/helpers/warm.py``) and, for each command,
forks it: the child takes the command's stdin, stdout, stderr (passed over a Unix socket, SCM_RIGHTS),
environment and directory and runs ``qtsd.cli`` as ``python -m`` does (runpy, ``__main__``, sys.argv),
then exits as that interpreter would (SystemExit, a traceback on stderr, atexit). It is a separate
process with its own pid, signals and exit status, like the one it stands for.

A helper script of the tests' own (SCRIPTS: ``python SCRIPT ...``) is forked as ``python SCRIPT`` runs it
(runpy.run_path, sys.path[0] its folder). What a fork cannot stand for runs as before, a fresh interpreter
(``subprocess``): any other command, a ``preexec_fn`` or ``pass_fds``. `qtsd ctl` and `qtsd --help` run fresh too: they
import little, and a fresh interpreter starts them sooner than a fork ends. There is one warm interpreter
for each environment of what an interpreter reads once at its start (PYTHON*, LD_*, the BLAS threads,
the locale) that the tests give.
tests/cli/test_imports.py and tests/cli/test_manners.py keep fresh interpreters on purpose: what a
command imports, and how it behaves as a command of its own.

``popen`` and ``run`` take subprocess's arguments and return a Popen-like ``Forked`` or a
CompletedProcess. ``QTSD_TEST_WARM=0`` turns forking off (every command a fresh interpreter).
"""

from __future__ import annotations

import atexit
import io
import json
import os
import select
import selectors
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
COMMAND = [sys.executable, "-m", "qtsd.cli"]
# What an interpreter or the libraries it loads read once, at its start: a child with other values of
# these cannot be a fork of the warm interpreter.
AT_START = ("PYTHON", "LD_", "OPENBLAS", "OMP_", "MKL_", "LC_", "LANG", "TZ", "MPL")
# qtsd's commands' imports (qtsd/cli/main.py imports each inside its command)
PRELOAD = ("qtsd.cli.main", "qtsd.cli.ctl", "qtsd.config", "qtsd.scenario", "qtsd.control", "qtsd.service.daemon",
           "qtsd.service.journal", "qtsd.recording.reader", "qtsd.recording.compaction", "qtsd.tools.replay",
           "qtsd.tools.export", "qtsd.tools.check", "qtsd.sim.dry_run", "qtsd.sim.hil")
# Scripts of the tests' that import only qtsd's modules: a fork runs them too (the recorder's stand-in, which
# the recording tests start and SIGKILL a dozen times a session)
SCRIPTS = (str(ROOT / "tests" / "helpers" / "recorder_child.py"),)


def default_env() -> dict:
    """The environment most tests give a qtsd command: this one, with the checkout on PYTHONPATH."""
    return dict(os.environ, PYTHONPATH=str(ROOT))


def _at_start(env) -> dict:
    return {k: v for k, v in env.items() if k.startswith(AT_START)}


# ---- the test's side -------------------------------------------------------------------------------

class _Warm:
    """A warm interpreter, started with ``env``: it forks the commands whose AT_START variables are its own."""

    def __init__(self, env: dict):
        self.env = env
        self.dir = tempfile.mkdtemp(prefix="qtsd-warm-")
        self.address = os.path.join(self.dir, "warm.sock")
        errors = Path(self.dir) / "stderr"
        # its stdin is a pipe held here: at its EOF (this session ended, however) it exits
        with open(errors, "wb") as stderr:
            self.proc = subprocess.Popen([sys.executable, str(Path(__file__)), self.address], env=self.env,
                                         stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=stderr)
        atexit.register(self.close)
        deadline = time.monotonic() + 120
        while not os.path.exists(self.address):
            if self.proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"the warm interpreter did not start: {errors.read_text()}")
            time.sleep(0.02)
        # A warning its imports printed would have been each command's, on the command's stderr: say so
        # rather than hide it from the tests that read that stderr.
        if errors.read_text():
            self.close()
            raise RuntimeError(f"importing qtsd's commands printed to stderr: {errors.read_text()}")

    def close(self):
        if self.proc.poll() is None:
            self.proc.stdin.close()
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


_warm: dict[tuple, _Warm] = {}  # one per environment at start (most tests give one of two or three)
_lock = threading.Lock()


def _the_warm(env: dict) -> _Warm:
    key = tuple(sorted(_at_start(env).items()))
    with _lock:
        if key not in _warm or _warm[key].proc.poll() is not None:
            _warm[key] = _Warm(env)
        return _warm[key]


def _what_to_run(args) -> tuple[str | None, list[str]] | None:
    """(None, its arguments) for ``python -m qtsd.cli ...``, (SCRIPT, its arguments) for ``python SCRIPT ...``
    of SCRIPTS, None for any other command."""
    args = [os.fspath(a) for a in args]
    if args[:3] == COMMAND:
        return None, args[3:]
    if args[:1] == COMMAND[:1] and len(args) > 1 and os.path.realpath(args[1]) in SCRIPTS:
        return os.path.realpath(args[1]), args[2:]
    return None


def forkable(args, kwargs) -> bool:
    """Whether this command can be a fork of a warm interpreter: ``python -m qtsd.cli`` or a script of SCRIPTS,
    with nothing subprocess does between fork and exec but the session."""
    if os.environ.get("QTSD_TEST_WARM", "1") == "0":
        return False
    what = _what_to_run(args)
    if what is None or set(kwargs) - {"text", "universal_newlines", "encoding", "errors", "start_new_session",
                                      "bufsize"}:
        return False
    if what[0] is None and what[1][:1] in (["ctl"], ["--help"]):
        # `qtsd ctl` imports neither numpy nor pydantic (tests/cli/test_imports.py): a fresh one starts in
        # 0.1 s, and a fork of the warm interpreter takes longer, tearing down what it had imported
        return False
    return kwargs.get("encoding") in (None, "utf-8") and kwargs.get("errors") in (None, "strict")


def ask_for_fork(address: str, request: bytes, fds: list[int]) -> socket.socket:
    """Send the warm interpreter at ``address`` a command to fork; the connection its replies come on.

    The one place a test starts a process through it, which tests/helpers/lanes.py watches as it watches
    subprocess (once the warm interpreter runs, no Popen does): so it connects only once it is let through."""
    conn = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        conn.connect(address)
        socket.send_fds(conn, [request], fds)
    except BaseException:
        conn.close()
        raise
    return conn


class Forked:
    """A command forked from the warm interpreter, with subprocess.Popen's interface as the tests use it."""

    def __init__(self, args, stdin=None, stdout=None, stderr=None, env=None, cwd=None, text=False,
                 universal_newlines=False, encoding=None, errors=None, start_new_session=False, bufsize=-1):
        self.args = args
        self.returncode: int | None = None
        self.text = bool(text or universal_newlines or encoding or errors)
        mine, theirs, close_after = {}, [], []
        for fd, spec in enumerate((stdin, stdout, stderr)):
            if spec is None:
                theirs.append(fd)
            elif spec == subprocess.PIPE:
                r, w = os.pipe()
                parent, child = (w, r) if fd == 0 else (r, w)
                mine[fd] = parent
                theirs.append(child)
                close_after.append(child)
            elif spec == subprocess.DEVNULL:
                n = os.open(os.devnull, os.O_RDWR)
                theirs.append(n)
                close_after.append(n)
            elif spec == subprocess.STDOUT and fd == 2:
                theirs.append(theirs[1])
            else:
                theirs.append(spec if isinstance(spec, int) else spec.fileno())
        env = dict(os.environ if env is None else env)
        script, argv = _what_to_run(args)
        request = {"script": script, "argv": argv, "cwd": os.fspath(cwd) if cwd else os.getcwd(),
                   "env": env, "session": bool(start_new_session)}
        data = json.dumps(request).encode()
        self._buffer = b""
        try:
            self._conn = ask_for_fork(_the_warm(env).address, struct.pack("<I", len(data)) + data, theirs)
            try:
                line = self._line(60.0)
                if not line.startswith("pid "):
                    raise RuntimeError(f"the warm interpreter did not fork: {line!r}")
                self.pid = int(line.split()[1])
            except BaseException:
                self._conn.close()
                raise
        except BaseException:
            for n in mine.values():
                os.close(n)
            raise
        finally:
            for n in close_after:
                os.close(n)

        def wrap(fd, mode):
            if fd not in mine:
                return None
            f = open(mine[fd], mode + "b", buffering=bufsize if bufsize != 1 else -1)
            return io.TextIOWrapper(f, encoding="utf-8", write_through=(fd == 0), line_buffering=(bufsize == 1)) \
                if self.text else f
        self.stdin, self.stdout, self.stderr = wrap(0, "w"), wrap(1, "r"), wrap(2, "r")

    def _line(self, timeout) -> str:
        """The warm interpreter's next line about this command; TimeoutExpired after ``timeout`` s."""
        deadline = None if timeout is None else time.monotonic() + timeout
        while b"\n" not in self._buffer:
            left = None if deadline is None else max(deadline - time.monotonic(), 0.0)
            if not select.select([self._conn], [], [], left)[0]:
                raise subprocess.TimeoutExpired(self.args, timeout)
            chunk = self._conn.recv(4096)
            if not chunk:
                raise RuntimeError(f"the warm interpreter ended before {self.args} did")
            self._buffer += chunk
        line, self._buffer = self._buffer.split(b"\n", 1)
        return line.decode()

    def _collect(self, timeout):
        if self.returncode is not None:
            return
        line = self._line(timeout)
        if not line.startswith("status "):
            raise RuntimeError(f"the warm interpreter lost the command: {line!r}")
        self.returncode = os.waitstatus_to_exitcode(int(line.split()[1]))
        self._conn.close()

    def poll(self):
        try:
            self._collect(0.0)
        except subprocess.TimeoutExpired:
            pass
        return self.returncode

    def wait(self, timeout=None):
        self._collect(timeout)
        return self.returncode

    def send_signal(self, sig):
        if self.poll() is None:  # not to a pid that may since be another process's
            os.kill(self.pid, sig)

    def terminate(self):
        self.send_signal(signal.SIGTERM)

    def kill(self):
        self.send_signal(signal.SIGKILL)

    def communicate(self, input=None, timeout=None):
        results = {}

        def read(name):
            stream = getattr(self, name)
            results[name] = stream.read()
            stream.close()
        readers = [threading.Thread(target=read, args=(n,), daemon=True) for n in ("stdout", "stderr")
                   if getattr(self, n) is not None]
        for t in readers:
            t.start()
        if self.stdin is not None:
            try:
                if input:
                    self.stdin.write(input)
                self.stdin.close()
            except BrokenPipeError:
                pass
        deadline = None if timeout is None else time.monotonic() + timeout
        for t in readers:
            t.join(None if deadline is None else max(deadline - time.monotonic(), 0.0))
            if t.is_alive():
                raise subprocess.TimeoutExpired(self.args, timeout)
        self.wait(None if deadline is None else max(deadline - time.monotonic(), 0.0))
        return results.get("stdout"), results.get("stderr")

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        for stream in (self.stdout, self.stderr, self.stdin):
            if stream is not None:
                stream.close()
        self.wait()


def popen(args, **kwargs):
    """subprocess.Popen(args, **kwargs), or a Forked when the command can be a fork (see forkable)."""
    rest = {k: v for k, v in kwargs.items() if k not in ("stdin", "stdout", "stderr", "env", "cwd")}
    if forkable(args, rest):
        return Forked(args, **kwargs)
    return subprocess.Popen(args, **kwargs)


def run(args, *, input=None, capture_output=False, timeout=None, check=False, **kwargs):
    """subprocess.run(args, ...), forked from the warm interpreter when it can be (see forkable)."""
    if capture_output:
        kwargs.update(stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    if input is not None:
        kwargs["stdin"] = subprocess.PIPE
    proc = popen(args, **kwargs)
    try:
        out, err = proc.communicate(input, timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        raise
    if check and proc.returncode:
        raise subprocess.CalledProcessError(proc.returncode, args, out, err)
    return subprocess.CompletedProcess(args, proc.returncode, out, err)


# ---- the warm interpreter's side ---------------------------------------------------------------------

def _serve(address: str) -> dict:
    """Fork a child for each request; returns only in a child, with its request."""
    import importlib

    for name in PRELOAD:
        importlib.import_module(name)
    listener = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    listener.bind(address + ".tmp")
    listener.listen(64)
    os.rename(address + ".tmp", address)  # the test side waits for this name: it is listening by then
    sel = selectors.DefaultSelector()
    sel.register(listener, selectors.EVENT_READ, "accept")
    sel.register(sys.stdin.fileno(), selectors.EVENT_READ, "parent")
    while True:
        for key, _ in sel.select():
            if key.data == "parent":  # the test session ended
                sys.exit(0)
            if key.data == "accept":
                conn, _ = listener.accept()
                try:
                    request, fds = _receive(conn)
                except (OSError, ValueError, struct.error) as e:  # cut short, or never sent: the next one
                    print(f"warm: a request not read: {e}", file=sys.stderr)
                    conn.close()
                    continue
                sys.stdout.flush()
                sys.stderr.flush()
                pid = os.fork()
                if pid == 0:
                    # Close the server's objects by their own close(), not by closerange alone: the selector
                    # and its keys hold a reference cycle, and a socket or epoll object the collector frees
                    # later closes its fd number again, by then a file of the command's.
                    for other in sel.get_map().values():
                        if isinstance(other.data, tuple):
                            other.data[1].close()
                    sel.close()
                    listener.close()
                    conn.close()
                    return {**request, "fds": fds}
                for n in fds:
                    os.close(n)
                try:
                    conn.sendall(f"pid {pid}\n".encode())
                except OSError:
                    pass  # its caller went away; the child's status is still collected below
                sel.register(os.pidfd_open(pid), selectors.EVENT_READ, (pid, conn))
            else:  # a child ended: its status to whoever started it
                pid, conn = key.data
                sel.unregister(key.fd)
                os.close(key.fd)
                _, status = os.waitpid(pid, 0)
                try:
                    conn.sendall(f"status {status}\n".encode())
                except OSError:
                    pass  # nobody waits for it any more
                conn.close()


def _receive(conn: socket.socket) -> tuple[dict, list[int]]:
    """A request and its three fds; ValueError or OSError (a timeout) for one cut short or never sent, so
    that no client can hold the server (the test side sends the whole request as it connects)."""
    conn.settimeout(10.0)
    data, fds, _, _ = socket.recv_fds(conn, 1 << 20, 3)
    try:
        if len(data) < 4 or len(fds) != 3:
            raise ValueError(f"{len(data)} bytes and {len(fds)} fds")
        (length,) = struct.unpack_from("<I", data)
        while len(data) < 4 + length:
            more = conn.recv(1 << 20)
            if not more:
                raise ValueError("a request cut short")
            data += more
        request = json.loads(data[4:4 + length])  # json.JSONDecodeError is a ValueError
    except BaseException:
        for n in fds:
            os.close(n)
        raise
    conn.settimeout(None)
    return request, fds


def _become(request: dict) -> None:
    """In the child: the command's stdio, directory, environment and argv, nothing of the server's."""
    for target, fd in enumerate(request["fds"]):
        os.dup2(fd, target, inheritable=True)
    os.closerange(3, os.sysconf("SC_OPEN_MAX"))  # close_range(2): one call
    if request["session"]:
        os.setsid()
    os.chdir(request["cwd"])
    # the command's environment, and what this interpreter's start added to it (the C locale's coercion to
    # C.UTF-8, PEP 538), as the command's own start would have
    added = {k: v for k, v in os.environ.items() if k.startswith(AT_START) and k not in request["env"]}
    os.environ.clear()
    os.environ.update(request["env"], **added)
    script = request["script"]
    sys.path[0] = os.path.dirname(script) if script else os.getcwd()  # as `python SCRIPT` or `python -m` puts it
    sys.argv = [script or "-m", *request["argv"]]


if __name__ == "__main__":
    _request = _serve(sys.argv[1])
    _become(_request)
    _script = _request["script"]
    del _request
    import runpy

    if _script:
        runpy.run_path(_script, run_name="__main__")
    else:
        runpy.run_module("qtsd.cli", run_name="__main__", alter_sys=True)
