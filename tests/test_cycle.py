"""One cycle on the simulated driver: what reaches the pumps when the DAQ or the cycle itself misbehaves."""

from __future__ import annotations

import time

from drivers.sim import SimDriver
from qtsd.config import Config
from qtsd.control import build_controller
from qtsd.cycle import ControlCycle
from qtsd.scenario import DEFAULT_SCENARIO, parse_scenario
from qtsd.simulate import VirtualClock


class SlowSimDriver(SimDriver):
    """The simulated DAQ with a read that takes 50 ms, as a USB device that hangs for a while."""

    def read_channels_v(self):
        time.sleep(0.05)
        return super().read_channels_v()


def _cycle(driver_cls=SimDriver, scenario=DEFAULT_SCENARIO):
    config = Config()
    clock = VirtualClock()
    driver = driver_cls(scenario, config, clock)
    driver.open()
    return ControlCycle(config, driver, build_controller(config)), clock, driver


def test_a_cycle_that_stalls_before_its_write_writes_the_safe_state():
    cycle, clock, driver = _cycle(SlowSimDriver)
    record = cycle.run(0.0, (0.0935, 0.0675), stall_s=0.01)
    assert record["mode"] == "safe" and record["pump_flow_m3s"] == [0.0, 0.0]
    assert "stalled" in record["fault"]
    assert driver.plant_state()["flow_m3s"] == [0.0, 0.0]
    record = cycle.run(4.0, (0.0935, 0.0675), stall_s=1.0)  # the same cycle with time to spare
    assert record["mode"] == "auto" and record["pump_flow_m3s"][0] > 0


def test_a_daq_that_fails_gets_the_safe_state_and_the_estimate_coasts():
    scenario = parse_scenario({"event": [{"kind": "daq_error", "at_s": 4.0, "duration_s": 8.0}]})
    cycle, clock, driver = _cycle(scenario=scenario)
    first = cycle.run(0.0, (0.0935, 0.0675))
    assert first["mode"] == "auto" and first["pump_flow_m3s"][0] > 0
    clock.t_s = 4.0
    failed = cycle.run(4.0, (0.0935, 0.0675))
    assert failed["mode"] == "safe" and failed["qp_status"] == "not_run"
    assert failed["pump_flow_m3s"] == [0.0, 0.0] and driver.plant_state()["flow_m3s"] == [0.0, 0.0]
    assert cycle.driver_failed and "read failed" in failed["fault"]
    clock.t_s = 12.0
    back = cycle.run(12.0, (0.0935, 0.0675))
    assert back["mode"] == "auto" and not cycle.driver_failed
