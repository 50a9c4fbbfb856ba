"""qtsd.cycle: what reaches the pumps after the controller has spoken.

The driver is the real simulated DAQ; the controller is a broken one that asks
for what the test gives it. Expected volts follow from the pump map by hand:
V = 0.5 V + q / (4e-6 m^3/s per V), flows clipped first to 4.15e-6..13.85e-6.
"""

import math

import numpy as np
import pytest

from drivers.sim import SimDriver
from qtsd.config import Config
from qtsd.control.controller import StepResult
from qtsd.cycle import ControlCycle
from qtsd.scenario import parse_scenario


class BrokenController:
    """Returns whatever flows it was told to, as a faulty controller would."""

    def __init__(self, flows_m3s):
        self.flows_m3s = np.array(flows_m3s, dtype=float)

    def step(self, levels_m, setpoint_m, applied_flows_m3s=None):
        z4, z2 = np.zeros(4), np.zeros(2)
        return StepResult(flows_m3s=self.flows_m3s, estimate_m=z4, disturbance_m=z4, target_levels_m=z4,
                          target_flows_m3s=z2, target_clipped=False, qp_status="not_used")

    def coast(self, applied_flows_m3s=None):
        pass


def run_one_cycle(flows_m3s):
    now = [0.0]
    driver = SimDriver(parse_scenario({"seed": 0}), Config(), lambda: now[0])
    driver.open()
    record = ControlCycle(Config(), driver, BrokenController(flows_m3s)).run(0.0, (0.1, 0.07))
    return record, driver


@pytest.mark.parametrize("flows", [(math.nan, 8e-6), (8e-6, math.inf), (-math.inf, math.nan)])
def test_a_non_finite_command_stops_the_pumps(flows):
    record, driver = run_one_cycle(flows)
    assert record["mode"] == "safe" and record["fault"] == "controller gave a non-finite flow"
    assert record["output_v"] == [0.5, 0.5]  # the zero-flow voltage: no flow
    assert record["pump_flow_m3s"] == [0.0, 0.0]
    assert driver.plant_state()["flow_m3s"] == [0.0, 0.0]


def test_a_command_beyond_the_flow_limits_is_clipped_to_them():
    record, driver = run_one_cycle((1e-3, -1e-3))
    assert record["mode"] == "auto" and record["fault"] is None
    assert record["output_v"] == pytest.approx([0.5 + 13.85e-6 / 4e-6, 0.5 + 4.15e-6 / 4e-6], rel=1e-12)
    assert record["pump_flow_m3s"] == pytest.approx([13.85e-6, 4.15e-6], rel=1e-12)
    assert driver.plant_state()["flow_m3s"] == pytest.approx([13.85e-6, 4.15e-6], rel=1e-12)
    assert record["controller_flows_m3s"] == [1e-3, -1e-3]  # the log keeps what was asked for
