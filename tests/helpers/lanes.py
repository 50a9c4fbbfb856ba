"""The two test lanes: what makes a test ``slow``, and the guard that holds unmarked tests to it.

A test is marked ``slow`` when it starts a process (a daemon, ``qtsd live``, a Dask cluster, a browser,
an interpreter, gcc), waits on the wall clock, or fuzzes hundreds of cases. ``pytest -m "not slow"`` is
the developers' lane; the test command of README.md runs both.

The guard: while an unmarked test sets up or runs (gcc building a C double is let through: it runs once a
session, for both lanes), starting a process (a subprocess, a fork, or a command forked from the warm
interpreter of tests/helpers/warm.py) or sleeping more than
``SLEEP_BUDGET_S`` on the wall clock fails it with a message that says to mark it. So a slow test
cannot slip into the fast lane unnoticed. ``QTSD_LANES_REPORT=FILE`` records such tests in FILE
instead of failing them (used once to find them).
"""

from __future__ import annotations

import _posixsubprocess
import os
import subprocess
import threading
import time

import pytest

from helpers import warm

SLEEP_BUDGET_S = 1.0  # literal sleeps an unmarked test may add up to, in the test's own thread


class SlowInFastLane(AssertionError):
    pass


class Guard:
    def __init__(self, nodeid: str, report: str | None):
        self.nodeid, self.report = nodeid, report
        self.slept_s = 0.0
        self.thread = threading.get_ident()
        self.found: list[str] = []

    def flag(self, what: str) -> None:
        if self.report:
            self.found.append(what)
            return
        raise SlowInFastLane(f"{self.nodeid} {what}: mark it @pytest.mark.slow (tests/helpers/lanes.py)")


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_setup(item):
    yield from _guarded(item)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_call(item):
    yield from _guarded(item)


def _compiles_a_double(args) -> bool:
    """gcc building a C double (tests/helpers/shared.py): once per session, shared by both lanes."""
    return bool(args) and isinstance(args[0], (list, tuple)) and bool(args[0]) and \
        os.path.basename(os.fsdecode(args[0][0])) == "gcc"


def _guarded(item):
    if item.get_closest_marker("slow") is not None:
        yield
        return
    guard = Guard(item.nodeid, os.environ.get("QTSD_LANES_REPORT"))
    # subprocess binds fork_exec at import, multiprocessing looks it up in _posixsubprocess: patch both
    patched = {(subprocess, "_fork_exec"): "starts a process", (_posixsubprocess, "fork_exec"): "starts a process",
               (os, "posix_spawn"): "starts a process", (os, "posix_spawnp"): "starts a process",
               (os, "fork"): "forks", (warm, "ask_for_fork"): "starts a process"}
    originals = {key: getattr(*key) for key in patched}

    def guarded(key):
        original, what = originals[key], patched[key]

        def call(*args, **kwargs):
            if not _compiles_a_double(args):
                guard.flag(what)
            return original(*args, **kwargs)
        return call

    sleep = time.sleep

    def guarded_sleep(seconds):
        if threading.get_ident() == guard.thread:
            guard.slept_s += max(float(seconds), 0.0)
            if guard.slept_s > SLEEP_BUDGET_S:
                guard.flag(f"sleeps {guard.slept_s:.1f} s on the wall clock")
        return sleep(seconds)

    for (module, name) in patched:
        setattr(module, name, guarded((module, name)))
    time.sleep = guarded_sleep
    try:
        yield
    finally:
        for (module, name), original in originals.items():
            setattr(module, name, original)
        time.sleep = sleep
        if guard.report and guard.found:
            with open(guard.report, "a") as f:
                f.write(f"{item.nodeid}\t{guard.found[0]}\n")
