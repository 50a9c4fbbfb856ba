"""What docs/developer/index.md states of the runner's timing constants, the unit's watchdog and the test
lanes holds in the code, the unit, pyproject.toml and .ci/run."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

from qtsd.config import Config

ROOT = Path(__file__).resolve().parents[2]
PAGE = re.sub(r"\s+", " ", (ROOT / "docs" / "developer" / "index.md").read_text())


def test_the_loop_s_wait_is_the_page_s():
    """"It waits in `select()` slices of at most 0.25 s, because Linux lets a long poll timeout fire late by 0.1 %
    of its length, and it sleeps the last 2 ms." """
    from qtsd.service.daemon import FINAL_SLEEP_S, MAX_SELECT_S

    assert f"slices of at most {MAX_SELECT_S:g} s" in PAGE
    assert f"it sleeps the last {FINAL_SLEEP_S * 1e3:g} ms" in PAGE
    assert MAX_SELECT_S * 0.001 <= 0.25e-3 + 1e-12  # the slack the slices leave: at most 0.25 ms


def test_the_watchdog_the_page_gives_is_the_unit_s():
    """"WatchdogSec is 30 s, over 7 periods." """
    unit = (ROOT / "systemd" / "qtsd.service").read_text()
    watchdog_s = float(re.search(r"^WatchdogSec=(\d+)s$", unit, re.M).group(1))
    periods = int(re.search(r"WatchdogSec is (\d+) s, over (\d+) periods", PAGE).group(2))
    assert f"WatchdogSec is {watchdog_s:g} s" in PAGE
    assert periods == int(watchdog_s // Config().controller.period_s)


def test_the_lanes_the_page_describes_are_the_suite_s():
    """"`.ci/run` runs the fast lane first [...] then the slow one; together they are every test. Every test has
    a 600 s timeout (pytest-timeout), and each run lists its ten slowest tests." """
    pytest_ini = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["pytest"]["ini_options"]
    assert f"Every test has a {pytest_ini['timeout']} s timeout (pytest-timeout)" in PAGE
    assert "--durations=10" in pytest_ini["addopts"].split() and "each run lists its ten slowest tests" in PAGE
    ci = (ROOT / ".ci" / "run").read_text()
    fast, slow = ci.index('pytest -q -m "not slow"'), ci.index("pytest -q -m slow")
    assert fast < slow  # the fast lane first
