"""Over the ADAM bus, every input over range (issue 10.1): the safe state in the cycle it happens.

The ADAM-4017+ (emulated in drivers/adam_emulator.py, behind a real pseudo-terminal) reports each
channel in engineering units, +dd.ddd mA, and holds a value beyond the format at +99.999
(format_value of drivers/adam_protocol.py). 99.999 mA is far above NE43's 21 mA failure limit (NAMUR
NE43: above 21 mA is a failed sensor), so no level is measured: the issue saw 12 of 12 cycles in
auto with the pumps running. Kept in its own file so it can be re-run on the ADAM driver as it
is rewritten.
"""

from __future__ import annotations

import time

import pytest

from drivers import make_driver
from drivers.adam_emulator import Adam4017, Adam4024, AdamBus, BusServer, PtyPort
from qtsd.config import parse_config
from qtsd.control import build_controller
from qtsd.runtime.cycle import ControlCycle
from qtsd.plant.signals import volts_for_flow


@pytest.fixture
def bus():
    levels = build_controller(parse_config({})).model.operating_levels_m
    currents_ma = [4.0 + 16.0 * h / 0.25 for h in levels] + [4.0] * 4  # the default calibration, 0-0.25 m
    ai = Adam4017(1, lambda: currents_ma)
    ao = Adam4024(2, now=time.monotonic())
    pty = PtyPort()
    server = BusServer(AdamBus([ai, ao], checksum=False), pty.master_fd).start()
    yield pty.slave_path, currents_ma, ao
    server.stop()
    pty.close()


def test_every_adam_input_over_range_is_the_safe_state_in_the_same_cycle(bus):
    port, currents_ma, ao = bus
    config = parse_config({"driver": {"kind": "adam", "port": str(port), "timeout_s": 0.25, "retries": 2}})
    driver = make_driver(config)
    driver.open()
    try:
        cycle = ControlCycle(config, driver, build_controller(config))
        setpoint = (0.0935, 0.0675)
        for k in range(3):
            record = cycle.run(4.0 * k, setpoint).record
        assert record["mode"] == "auto" and record["pump_flow_m3s"][0] > 0
        currents_ma[:4] = [120.0] * 4  # beyond +99.999: the module reports +99.999
        safe_v = list(volts_for_flow(config.safety.safe_flows_m3s, config.pumps))
        records = [cycle.run(4.0 * k, setpoint).record for k in range(3, 15)]
    finally:
        driver.close()
    assert all(r["raw_v"] == pytest.approx([99.999e-3 * 220.0] * 4) for r in records)
    assert [r["mode"] for r in records] == ["safe"] * 12
    assert all(r["pump_flow_m3s"] == list(config.safety.safe_flows_m3s) for r in records)
    assert ao.outputs_v[:2] == pytest.approx(safe_v)  # what the module really drives now
    assert all("safe_state" in r["alarms"] and "sensor_failed:h1" in r["alarms"] for r in records)
