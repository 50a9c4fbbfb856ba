"""The runner's order of work: a re-linearisation is built after a cycle's write, before the next read.

The real runner, control cycle, safety layer, simulated plant and controller on a
virtual clock (qtsd.sim.dry_run.dry_runner). The driver is wrapped only to note,
at each read and each write, where the controller's model is linearised.
"""

from __future__ import annotations

import numpy as np

from drivers import make_driver
from qtsd.config import parse_config
from qtsd.control import build_controller
from qtsd.runtime.clock import VirtualClock
from qtsd.runtime.runner import dry_runner
from qtsd.scenario import parse_scenario

START = [0.1211, 0.0935, 0.0899, 0.0675]  # eq. (5) at the operating flows (ERRATA.md)


class Noting:
    """The simulated DAQ; each read and write notes the operating flows of the controller's model."""

    def __init__(self, driver, controller, notes):
        self._driver, self._controller, self._notes = driver, controller, notes

    def read_channels_v(self):
        self._notes.append(("read", tuple(self._controller.model.operating_flows_m3s)))
        return self._driver.read_channels_v()

    def write_outputs_v(self, volts):
        self._notes.append(("write", tuple(self._controller.model.operating_flows_m3s)))
        return self._driver.write_outputs_v(volts)

    def __getattr__(self, name):
        return getattr(self._driver, name)


def test_the_rebuild_runs_after_the_write_of_the_cycle_whose_target_moved_and_before_the_next_read():
    config = parse_config({"model": {"linearisation": "target"}})
    scenario = parse_scenario({"duration_s": 80.0, "plant": {"initial_levels_m": START, "sensor_noise_std_m": 0.0},
                               "setpoint": [{"at_s": 0.0, "h2_m": 0.0935, "h4_m": 0.0675},
                                            {"at_s": 20.0, "h2_m": 0.1425, "h4_m": 0.100}]})
    clock = VirtualClock(config.controller.period_s)
    controller = build_controller(config)
    notes, records = [], []
    driver = make_driver(config, scenario, clock, kind="sim")
    driver.open()
    runner = dry_runner(config, Noting(driver, controller, notes), controller, clock, None, scenario,
                        observers=(lambda r, t, record, truth: records.append(record),),
                        schedule=lambda t: (0.0935, 0.0675) if t < 20.0 else (0.1425, 0.100))
    runner.run(20)
    driver.close()
    first = [k for k, r in enumerate(records) if r["relinearised"]]
    assert first and first[0] == 6  # the setpoint steps in cycle 5 (20 s); cycle 6 runs on the new model
    k = first[0]
    configured = tuple(config.model.operating_flows_m3s)
    reads = [flows for what, flows in notes if what == "read"]
    writes = [flows for what, flows in notes if what == "write"]
    # cycle k - 1 computed and wrote its flows on the configured model; cycle k read on the new one
    assert writes[k - 1] == configured and reads[k - 1] == configured
    assert reads[k] != configured and reads[k] == tuple(records[k]["operating_flows_m3s"])
    assert records[k - 1]["operating_flows_m3s"] == list(configured)
    # a dry run has no wall-clock timing in its records, between cycles included
    assert all("between_cycles_s" not in r for r in records)
    np.testing.assert_allclose(records[-1]["setpoint_m"], (0.1425, 0.100))
