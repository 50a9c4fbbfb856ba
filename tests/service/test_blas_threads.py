"""The daemon runs numpy's BLAS on one thread unless the user says otherwise (qtsd.ONE_BLAS_THREAD says why).

OpenBLAS starts its worker threads when numpy loads, one per core beyond the first unless
OPENBLAS_NUM_THREADS says how many (OpenBLAS's user manual, "Setting the number of threads using environment
variables"). So a daemon that loaded numpy with the default pool has more threads than one told to use
one. (numpy's and scipy's wheels each bundle their own OpenBLAS, and each reads the variable.) Each
daemon here is a fresh interpreter (a fork of the tests' warm one would inherit its numpy).
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from qtsd import ONE_BLAS_THREAD

ROOT = Path(__file__).resolve().parents[2]

pytestmark = pytest.mark.slow


def _threads_once_serving(tmp_path: Path, name: str, blas: dict) -> int:
    """Start `qtsd run` on the simulated plant with ``blas`` as its only BLAS variables; its thread count
    once it serves its socket."""
    where = tmp_path / name
    where.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ONE_BLAS_THREAD} | blas | {"PYTHONPATH": str(ROOT)}
    socket = where / "ctl.sock"
    proc = subprocess.Popen([sys.executable, "-m", "qtsd.cli", "run", "--speed", "10", "--socket", str(socket),
                             "--log", str(where / "run.mcap")], env=env, cwd=where,
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 60
        while not socket.exists():
            assert proc.poll() is None and time.monotonic() < deadline, f"qtsd run ({name}) did not serve"
            time.sleep(0.05)
        return len(os.listdir(f"/proc/{proc.pid}/task"))
    finally:
        proc.kill()
        proc.wait()


@pytest.mark.skipif(os.cpu_count() < 2, reason="OpenBLAS starts no pool on one core: nothing to tell apart")
def test_the_daemon_runs_one_blas_thread_unless_the_user_sets_another_count(tmp_path):
    unset = _threads_once_serving(tmp_path, "unset", {})
    one = _threads_once_serving(tmp_path, "one", {"OPENBLAS_NUM_THREADS": "1"})
    two = _threads_once_serving(tmp_path, "two", {"OPENBLAS_NUM_THREADS": "2"})
    assert unset == one, f"with OPENBLAS_NUM_THREADS unset the daemon has {unset} threads, with 1 it has {one}"
    # numpy's and scipy's wheels each bundle an OpenBLAS, so two threads each add one or two threads
    assert two > one, f"a user's OPENBLAS_NUM_THREADS=2 gives {two} threads against {one}: not respected"
