"""`qtsd plant`'s options for the emulated modules: a wrong one is one line; over-range readings reach the driver.

Over range on the ADAM-4017+ reads +999999 (the 4017+ command set table, ADAM 4000 Series User's Manual
p. 4-16); +99.999 mA is what a hostile bus could send in the ordinary format.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
import time

import pytest

from drivers import make_driver
from qtsd.config import parse_config
from helpers import warm
from helpers.service_harness import ROOT

pytestmark = pytest.mark.slow  # starts processes or waits on the wall clock (tests/helpers/lanes.py)


def _plant(*options: str) -> subprocess.Popen:
    return warm.popen([sys.executable, "-m", "qtsd.cli", "plant", "--pty", "--duration-s", "100000", *options],
                            env=dict(os.environ, PYTHONPATH=str(ROOT)), stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)


def test_an_unknown_input_range_is_one_line():
    proc = _plant("--input-range", "99")
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 2 and err.strip().count("\n") == 0
    assert "--input-range '99': not an ADAM-4017+ range code" in err


@pytest.mark.parametrize("form, expected_v", [("marker", math.inf), ("value", 99.999e-3 * 220.0)])
def test_over_range_on_every_channel_from_the_start(form, expected_v):
    proc = _plant("--over-range", form, "--faults-from-s", "0")
    try:
        port = proc.stdout.readline().strip()
        assert port.startswith("/dev/"), proc.stderr.read()
        d = make_driver(parse_config({"driver": {"kind": "adam", "port": port, "timeout_s": 0.25}}))
        deadline = time.monotonic() + 10
        while True:  # the faults begin at the plant's first turn
            d.open()
            volts = d.read_channels_v()
            d.close()
            # approx, as asserted below: the value form reads 21.999779999999998 V, not 99.999e-3 * 220.0,
            # and an exact == waited out the whole deadline each time
            if volts[0] == pytest.approx(expected_v) or time.monotonic() > deadline:
                break
            time.sleep(0.05)
        assert volts == pytest.approx([expected_v] * 4)
    finally:
        proc.terminate()
        proc.wait(10)
