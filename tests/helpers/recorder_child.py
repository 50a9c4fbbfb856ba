"""A stand-in for the daemon's loop, run by the tests as a subprocess: write a cycle, commit, repeat.

    python recorder_child.py kill DIR          # cycles forever; prints "committed K" after each commit
    python recorder_child.py diskfull DIR LIMIT  # RLIMIT_FSIZE = LIMIT bytes until a fault, 0 for 5 cycles, then lifted
    python recorder_child.py sim DIR           # the real control cycle on the simulated plant, files rotated
                                               # every 200 s; prints "committed K" after each commit
    python recorder_child.py simfull DIR LIMIT  # that cycle for 150 cycles, with diskfull's disk, then closes
    python recorder_child.py rotate DIR OFFSET  # as the daemon's recorder: a file every ROTATE_CYCLES, a RETAIN_BYTES
                                               # budget, compaction; prints "rotating K" before a commit that
                                               # rotates, "committed K" after each, "rotated K S" after a rotation;
                                               # ends by itself after ROTATE_CYCLES * 10 cycles; can stop
                                               # at a point of a rotation for its SIGKILL (rotate's pause)
    python recorder_child.py forks FD          # rotate's children, forked from this one process (RotationForks)

It uses RotatingRecorder exactly as the daemon will: write() the cycle's
messages, then commit() once per cycle, and never a try/except around them.
"""

from __future__ import annotations

import json
import math
import os
import resource
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

from qtsd.config import Config, RecorderSection
from qtsd.recording.rotation import RotatingRecorder

PERIOD_S = 4.0
START_NS = 1_800_000_000_000_000_000
ROTATE_CYCLES = 100  # rotate's files: one every 100 cycles (recorder.rotate_interval_s), about 30 kB
ROTATE_BYTES = 64 * 1024  # the least recorder.rotate_size_bytes allows (rotate's files stay below it)
RETAIN_BYTES = 1024 * 1024  # the least recorder.retain_total_bytes allows


def kill_after(mode: str, directory, cycles: int, env: dict) -> int:
    """Run this script's ``mode`` ("kill" or "sim") as a child and SIGKILL it as soon as it has
    committed cycle ``cycles``; returns the last cycle it said it committed (-1 if none)."""
    from helpers import warm  # (the test's side only: this file, run as a script, has no `helpers` to import)

    # forked from the warm interpreter (tests/helpers/warm.py's SCRIPTS): a process of its own, without a fresh
    # interpreter's imports before its first cycle
    child = warm.popen([sys.executable, __file__, mode, str(directory)], env=env, stdout=subprocess.PIPE,
                       text=True)
    last = -1
    try:
        for line in child.stdout:
            last = int(line.split()[1])
            if last >= cycles:
                break
    finally:
        child.send_signal(signal.SIGKILL)
        child.wait()
    return last


def compactions_of(directory) -> list[int]:
    """The pids of compaction and repair children (the recorder's) still at work on files of ``directory``."""
    pids = []
    for proc in Path("/proc").iterdir():
        try:
            args = (proc / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if b"qtsd.recording.compaction" in args and any(str(directory).encode() in a for a in args):
            pids.append(int(proc.name))
    return pids


def cycle(k: int) -> dict:
    # plausible numbers that differ every cycle, so that each cycle can be recognised in the log
    return {"t_s": k * PERIOD_S, "levels_m": [0.1 + 1e-6 * k, 0.12, 0.09, math.nan], "setpoint_m": [0.12, 0.1],
            "pump_flow_m3s": [8e-6 + 1e-12 * k, 7.5e-6], "mode": "auto", "qp_status": "solved",
            "compute_s": 0.001, "alarms": [], "trips": [], "cycle_s": 0.002}


def recorder(directory: str, start_offset_s: float = 0.0, **overrides) -> RotatingRecorder:
    """The daemon's recorder in ``directory``; a later run starts ``start_offset_s`` after the first."""
    settings = {"directory": directory, "fsync": False, "compact": False, **overrides}
    return RotatingRecorder(directory, RecorderSection(**settings), START_NS + int(start_offset_s * 1e9),
                            {"version": "test", "controller": "mpc", "config": Config().model_dump_json()})


def kill(directory: str) -> None:
    rec = recorder(directory)
    k = 0
    while True:
        rec.write("/qtsd/cycle", k * PERIOD_S, cycle(k))
        rec.commit()
        print(f"committed {k}", flush=True)
        k += 1
        time.sleep(0.002)


def rotate(directory: str, start_offset_s: float, pause: str | None = None, rotation: int = 1) -> None:
    """With ``pause``, it stops in its ``rotation``-th rotation, prints "paused WHERE" and waits for its SIGKILL:
    "closed" once the last file is closed (footer, compaction started, retention applied) and before the next is
    made, "made" once the next file is open and before its header is committed, "first" once the next file
    holds its first cycle. The recorder's code runs as it is; the pause only says where the kill lands."""
    import qtsd.recording.rotation as rotation_module

    rotations, rotated_at = 0, -1

    def paused(where: str) -> None:
        if where == pause and rotations == rotation:
            print(f"paused {where}", flush=True)
            time.sleep(600)

    if pause == "closed":
        retention = rotation_module.apply_retention

        def retention_then_pause(*args, **kwargs):
            retention(*args, **kwargs)
            paused("closed")
        rotation_module.apply_retention = retention_then_pause  # (this process's own: a forked child's)
    elif pause == "made":
        class PausedRecorder(rotation_module.Recorder):
            def __init__(self, *args, **kwargs):
                super().__init__(*args, **kwargs)
                paused("made")
        rotation_module.Recorder = PausedRecorder
    rec = recorder(directory, start_offset_s, rotate_interval_s=ROTATE_CYCLES * PERIOD_S,
                   rotate_size_bytes=ROTATE_BYTES, retain_total_bytes=RETAIN_BYTES, compact=True)
    for k in range(ROTATE_CYCLES * 10):  # (each rotation starts a compaction child: not without end)
        t_s = k * PERIOD_S
        rec.write("/qtsd/cycle", t_s, cycle(k))
        rotating = rec._rotate_due(t_s)  # a peek, for the test to time its SIGKILL: the commit below rotates
        if rotating:
            rotations += 1
            time.sleep(0.01)  # the reader has read every line before this one: it times its kill from the next
            print(f"rotating {k}", flush=True)
            started = time.perf_counter()
        rec.commit()
        print(f"committed {k}", flush=True)
        if rotating:
            print(f"rotated {k} {time.perf_counter() - started:.6f}", flush=True)
            rotated_at = k
        elif rotations and k == rotated_at + 1:  # the next file's first cycle is committed
            paused("first")


class RotationForks:
    """``rotate`` children, each a process of its own forked from one server that imported qtsd once.

    A fresh interpreter pays ~0.8 s of CPU importing qtsd before its first cycle; a kill in rotation needs
    none of that, only a process of its own with the recorder's files open. The server forks one child per
    ``start`` with the child's stdout on a pipe of the caller's (passed over a Unix socket, SCM_RIGHTS), and
    reaps it only when told to, so that its pid cannot be reused before the caller's SIGKILL."""

    def __init__(self, env: dict, stderr):
        self._sock, theirs = socket.socketpair()
        # one BLAS thread: the children fork from a process without threads
        env = {**env, "OPENBLAS_NUM_THREADS": "1", "OMP_NUM_THREADS": "1"}
        self._server = subprocess.Popen([sys.executable, __file__, "forks", str(theirs.fileno())], env=env,
                                        pass_fds=[theirs.fileno()], stdin=subprocess.DEVNULL, stderr=stderr)
        theirs.close()
        self._replies = self._sock.makefile("r")

    def _ask(self, message: dict, fds: list[int] = ()) -> str:
        socket.send_fds(self._sock, [json.dumps(message).encode() + b"\n"], list(fds))
        reply = self._replies.readline()
        assert reply, f"the fork server died (exit {self._server.wait()})"
        return reply.strip()

    def start(self, directory, start_offset_s: float, pause: str | None = None, rotation: int = 1):
        """(pid, its stdout as text) of a new ``rotate`` child (``pause`` and ``rotation``: see rotate)."""
        read, write = os.pipe()
        try:
            pid = int(self._ask({"rotate": [str(directory), start_offset_s, pause, rotation]}, [write]))
        finally:
            os.close(write)
        return pid, os.fdopen(read, "r")

    def reap(self, pid: int) -> None:
        """Wait for the child ``pid`` (killed, or ended by itself)."""
        assert self._ask({"reap": pid}) == f"reaped {pid}"

    def close(self) -> None:
        self._replies.close()
        self._sock.close()  # the server sees its socket closed and ends
        self._server.wait(30)


def _forks(fd: int) -> None:
    sock = socket.socket(fileno=fd)
    while True:
        message, fds, _, _ = socket.recv_fds(sock, 4096, 1)
        if not message:
            return
        message = json.loads(message)
        if "reap" in message:
            os.waitpid(message["reap"], 0)
            sock.sendall(f"reaped {message['reap']}\n".encode())
            continue
        directory, start_offset_s, pause, rotation = message["rotate"]
        pid = os.fork()
        if pid == 0:  # the child: its stdout on the caller's pipe, then the recorder as the daemon runs it
            code = 1
            try:
                sock.close()
                os.dup2(fds[0], 1)
                os.close(fds[0])
                rotate(directory, start_offset_s, pause, rotation)
                code = 0
            finally:
                sys.stdout.flush()
                os._exit(code)
        os.close(fds[0])
        sock.sendall(f"{pid}\n".encode())


def diskfull(directory: str, limit_bytes: int) -> None:
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # else the kernel kills us; ignored, write() gets EFBIG
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    resource.setrlimit(resource.RLIMIT_FSIZE, (limit_bytes, hard))
    rec = recorder(directory)
    faults = []
    first_fault = lifted_at = None
    for k in range(200):
        rec.write("/qtsd/cycle", k * PERIOD_S, cycle(k))
        rec.commit()
        faults.append(rec.fault)
        if rec.fault and first_fault is None:
            first_fault = k
            # the disk is now full for every file, the new ones the recorder will try included
            resource.setrlimit(resource.RLIMIT_FSIZE, (0, hard))
        if first_fault is not None and lifted_at is None and k >= first_fault + 5:
            resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))  # space again
            lifted_at = k
    rec.close()
    print(json.dumps({"faults": faults, "first_fault": first_fault, "lifted_at": lifted_at,
                      "files": [str(f) for f in rec.files]}))


def sim(directory: str, limit_bytes: int | None = None, cycles: int | None = None) -> None:
    """The loop the daemon will run, on the simulated plant and a virtual clock, never ending; with
    ``limit_bytes``, 150 cycles on a disk that fills up as diskfull's does, then a clean close; with
    ``cycles``, that many, then a clean close."""
    from drivers.sim import SimDriver
    from qtsd.control import build_controller
    from qtsd.runtime.cycle import ControlCycle
    from qtsd.scenario import DEFAULT_SCENARIO
    from qtsd.runtime.clock import VirtualClock

    config = Config()
    clock = VirtualClock()
    driver = SimDriver(DEFAULT_SCENARIO, config, clock)
    driver.open()
    loop = ControlCycle(config, driver, build_controller(config))
    hard = first_fault = None
    if limit_bytes is not None:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit_bytes, hard))
    rec = recorder(directory, rotate_interval_s=200.0, compact=True)  # as the daemon: compact closed files
    k = 0
    if limit_bytes is not None:
        cycles = 150
    while cycles is None or k < cycles:
        clock.t_s = t = k * PERIOD_S
        sp = DEFAULT_SCENARIO.setpoint_at(t % DEFAULT_SCENARIO.duration_s)
        record = loop.run(t, (sp.h2_m, sp.h4_m)).record
        if k == 60:  # as the safety layer asks on a diverged estimate: reset after this cycle, and say so
            loop.controller.reset()
            record["controller_reset"] = True
            rec.event(t, "controller_reset", "test: estimator reinitialised")
        rec.write("/qtsd/cycle", t, record)
        rec.commit()
        print(f"committed {k}", flush=True)
        if limit_bytes is not None:
            if rec.fault and first_fault is None:
                first_fault = k
                resource.setrlimit(resource.RLIMIT_FSIZE, (0, hard))  # full for the new files too
            if first_fault is not None and k == first_fault + 5:
                resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
        k += 1
    rec.close()


if __name__ == "__main__":
    if sys.argv[1] == "kill":
        kill(sys.argv[2])
    elif sys.argv[1] == "sim":
        sim(sys.argv[2])
    elif sys.argv[1] == "simfull":
        sim(sys.argv[2], int(sys.argv[3]))
    elif sys.argv[1] == "rotate":
        rotate(sys.argv[2], float(sys.argv[3]))
    elif sys.argv[1] == "forks":
        _forks(int(sys.argv[2]))
    else:
        diskfull(sys.argv[2], int(sys.argv[3]))
