"""The output latch (qtsd.runtime.latch): what the pump outputs are known to hold after each write.

The expected flows come from the default pump of the configuration reference (docs/configuration.md): 4e-6 m3/s
(4 ml/s) per volt above the 0.5 V dead zone, so 2.5 V gives 8 ml/s and 1.5 V gives 4 ml/s.
"""

import math

import pytest

from qtsd.config import Config
from qtsd.runtime.latch import OutputLatch

ML = 1e-6


def _latch() -> OutputLatch:
    return OutputLatch(Config().pumps)


def test_a_daq_powers_up_at_0_v_and_delivers_nothing():
    latch = _latch()
    assert latch.held_v == [0.0, 0.0] and latch.delivered_at_most_m3s() == (0.0, 0.0)


def test_an_acknowledged_write_is_what_the_outputs_hold_and_the_pumps_get():
    latch = _latch()
    applied, held = latch.written([2.5, 1.5], acknowledged=True)
    assert held == [2.5, 1.5]
    assert applied == pytest.approx((8 * ML, 4 * ML))
    assert latch.delivered_at_most_m3s() == pytest.approx((8 * ML, 4 * ML))


def test_a_failed_write_of_something_else_leaves_the_outputs_unknown_and_the_budget_counts_the_larger():
    latch = _latch()
    latch.written([2.5, 1.5], acknowledged=True)  # 8 and 4 ml/s
    applied, held = latch.written([1.5, 2.5], acknowledged=False)  # asked for 4 and 8 ml/s: did it arrive?
    assert held is None and all(math.isnan(q) for q in applied)
    assert latch.applied_flows_m3s is None
    # either write may be what the pumps run on: 8 ml/s at most on each
    assert latch.delivered_at_most_m3s() == pytest.approx((8 * ML, 8 * ML))
    # it stays unknown however often the same failed write is tried, until one is acknowledged
    assert latch.written([1.5, 2.5], acknowledged=False)[1] is None
    assert latch.written([0.0, 0.0], acknowledged=True)[1] == [0.0, 0.0]


def test_a_failed_write_of_what_the_outputs_already_hold_keeps_them_known():
    latch = _latch()
    latch.written([0.0, 0.0], acknowledged=True)  # the safe state, acknowledged
    applied, held = latch.written([0.0, 0.0], acknowledged=False)  # the DAQ answers no more, same ask
    assert held == [0.0, 0.0] and applied == (0.0, 0.0)
    assert latch.delivered_at_most_m3s() == (0.0, 0.0)
