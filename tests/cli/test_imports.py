"""Each command loads only what it runs (issue 21): the parser and `qtsd ctl` answer without scipy, and the
daemon without what scipy would load for nothing (numpy.testing, numpy.f2py: qtsd.cli.lean).

Seen in a fresh interpreter's ``sys.modules`` after the command, not by timing, so load cannot move it.
scipy.stats alone cost 1.3-1.7 s and 115 MB of every `qtsd ctl` before (the parser loaded qtsd.identify).
"""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import pytest

# A fresh interpreter runs `qtsd ARGS` through the CLI's own entry (main), then names what it loaded.
# For `qtsd ctl`, a Unix socket on a thread answers the one request, so the client's whole path runs:
# the parser, the request, the reply and its printing.
CHILD = textwrap.dedent("""
    import json, os, socket, sys, tempfile, threading
    args = json.loads(sys.argv[1])
    if "SOCKET" in args:
        path = os.path.join(tempfile.mkdtemp(), "control.sock")
        server = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        server.bind(path)
        server.listen(1)

        def answer():
            client, _ = server.accept()
            while not client.recv(4096).endswith(b"\\n"):
                pass
            client.sendall(b'{"ok": true, "reset": "all"}\\n')
            client.close()

        threading.Thread(target=answer, daemon=True).start()
        args = [path if a == "SOCKET" else a for a in args]
    from qtsd.cli.main import main
    try:
        status = main(args)
    except SystemExit as e:
        status = e.code
    # a module bound lazily (qtsd.cli.lean) and never read has not run: it is not loaded
    from importlib.util import _LazyModule
    print(json.dumps({"status": status, "modules": sorted(n for n, m in list(sys.modules.items())
                                                          if not isinstance(m, _LazyModule))}))
""")

HEAVY = ("scipy", "numpy", "pydantic", "qtsd.config", "qtsd.control", "qtsd.plant", "qtsd.identify.report",
         "qtsd.identify.fits", "qtsd.recording.reader")


def _loaded(args: list[str]) -> tuple[object, str, set[str]]:
    done = subprocess.run([sys.executable, "-c", CHILD, json.dumps(args)], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 0, done.stderr
    *printed, last = done.stdout.splitlines()
    report = json.loads(last)
    return report["status"], "\n".join(printed), set(report["modules"])


def _heavy(modules: set[str]) -> list[str]:
    return sorted(m for m in modules if any(m == h or m.startswith(h + ".") for h in HEAVY))


@pytest.mark.slow
@pytest.mark.parametrize("args", [["--help"], ["ctl", "--help"], ["ctl", "status", "--help"], ["identify", "--help"]])
def test_help_loads_no_scipy_numpy_or_configuration(args):
    status, printed, modules = _loaded(args)
    assert status == 0 and "usage: qtsd" in printed
    assert _heavy(modules) == []


@pytest.mark.slow
def test_qtsd_ctl_talks_to_the_socket_without_the_controller_or_the_configuration():
    status, printed, modules = _loaded(["ctl", "--socket", "SOCKET", "reset"])
    assert (status, printed) == (0, "ok: reset all")
    assert _heavy(modules) == []


@pytest.mark.slow
def test_the_rehearse_choices_still_come_from_the_experiments():
    """The parser reads the experiments' names lazily; an unknown one is still refused with the list."""
    done = subprocess.run([sys.executable, "-m", "qtsd.cli", "rehearse", "no-such", "--log", "x.mcap"],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 2
    assert "invalid choice: 'no-such'" in done.stderr and "'drain-a2'" in done.stderr and "'steady-states'" in done.stderr


# What scipy.linalg loaded that no command reads: 6 MB of the daemon's resident memory (qtsd.cli.lean).
# charset_normalizer and importlib's metadata came with numpy.f2py's parser and numpy.testing.
UNUSED = ("numpy.testing", "numpy.f2py", "numpy.polynomial", "charset_normalizer", "pydoc")


def _unused(modules: set[str]) -> list[str]:
    return sorted(m for m in modules if any(m == u or m.startswith(u + ".") for u in UNUSED))


@pytest.mark.slow
def test_the_daemon_runs_its_cycles_without_numpy_testing_or_f2py(tmp_path):
    """`qtsd run` designs its controller (scipy.linalg, PIQP) and runs cycles, and never runs numpy.testing,
    numpy.f2py or what they import."""
    status, printed, modules = _loaded(["run", "config/sim.toml", "--cycles", "3", "--speed", "400",
                                        "--socket", str(tmp_path / "control.sock")])
    assert status == 0
    assert {"scipy.linalg", "piqp", "qtsd.service.daemon", "qtsd.control.mpc"} <= modules  # it did design and run
    assert _unused(modules) == []


DEFERRED_STILL_WORK = textwrap.dedent("""
    import sys
    from qtsd.cli.lean import DEFERRED, defer_unused_modules
    defer_unused_modules()
    import scipy.linalg
    from importlib.util import _LazyModule
    assert all(isinstance(sys.modules[n], _LazyModule) for n in DEFERRED if n in sys.modules), "ran already"
    import numpy as np
    from numpy.testing import assert_array_equal
    assert_array_equal(np.arange(3), [0, 1, 2])
    assert np.polynomial.Polynomial([1.0, 2.0])(3.0) == 7.0
    assert np.char.upper("tank") == "TANK" and np.strings.lower("H2") == "h2"
    assert np.rec.fromrecords([(1, 2.0)], names="a,b").b[0] == 2.0
    assert hasattr(np.ctypeslib, "as_array") and hasattr(np.f2py, "run_main")
    import pydoc
    assert "len" in pydoc.render_doc(len)
    print("ok", sorted(n for n in DEFERRED if not isinstance(sys.modules.get(n), _LazyModule)))
""")


@pytest.mark.slow
def test_a_deferred_module_is_the_real_one_when_code_uses_it():
    """Deferring changes when a module runs, not what it is: each works as numpy's and Python's manuals say."""
    done = subprocess.run([sys.executable, "-c", DEFERRED_STILL_WORK], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split(" ", 1)[0] == "ok"
    assert "numpy.testing" in done.stdout and "pydoc" in done.stdout  # loaded on use
