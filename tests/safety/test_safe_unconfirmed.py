"""`safe` only when the safe outputs were written and acknowledged (issue 10.5).

An unplugged USB-4716 holds its outputs (the issue measured 3.99 V and 1.49 V held while the log
said 0 V and `safe`). When a write fails, the record says `safe_unconfirmed`, the outputs are
unknown (NaN in the record, null in the log), and the alarm `outputs_unconfirmed` stays until a
write succeeds. Checked in-process with a driver whose write raises DriverError, and with the daemon
on the C double of libbiodaq.so unplugged (the double's ErrorDeviceNotExist, 0xE0000015).
"""

from __future__ import annotations

import pytest
import json
import math
import time

import jsonschema
from mcap.reader import make_reader

from drivers import DriverError
from drivers.sim import SimDriver
from qtsd.config import Config
from qtsd.control import build_controller
from qtsd.runtime.cycle import ControlCycle
from qtsd.recording.writer import TOPICS, Recorder
from qtsd.scenario import DEFAULT_SCENARIO
from qtsd.runtime.clock import VirtualClock
from helpers.service_harness import DaemonProcess, events_of, read_log

SETPOINT_M = (0.0935, 0.0675)


class UnpluggableSim(SimDriver):
    """The simulated DAQ, whose writes fail while ``unplugged`` (the reads still answer)."""

    unplugged = False

    def write_outputs_v(self, volts):
        if self.unplugged:
            raise DriverError("sim: write failed: the device is gone (test)")
        super().write_outputs_v(volts)


def test_a_failed_write_is_safe_unconfirmed_with_unknown_outputs_until_a_write_succeeds(tmp_path):
    config = Config()
    clock = VirtualClock()
    driver = UnpluggableSim(DEFAULT_SCENARIO, config, clock)
    driver.open()
    cycle = ControlCycle(config, driver, build_controller(config))
    log = tmp_path / "run.mcap"
    recorder = Recorder(log, time.time_ns(), {"version": "test"})
    records, events = [], []
    for k in range(9):
        clock.t_s = 4.0 * k
        driver.unplugged = 3 <= k < 6
        outcome = cycle.run(clock.t_s, SETPOINT_M)
        records.append(outcome.record)
        events.extend(outcome.events)
        recorder.write("/qtsd/cycle", clock.t_s, records[-1])
    recorder.close()
    before, failed, after = records[:3], records[3:6], records[6:]
    assert all(r["mode"] == "auto" and "outputs_unconfirmed" not in r["alarms"] for r in before)
    for r in failed:
        assert r["mode"] == "safe_unconfirmed" and "write failed" in r["fault"]
        assert all(math.isnan(v) for v in r["output_v"]) and all(math.isnan(q) for q in r["pump_flow_m3s"])
        assert "outputs_unconfirmed" in r["alarms"]
    assert after[0]["mode"] in ("auto", "safe") and "outputs_unconfirmed" not in after[0]["alarms"]
    assert all(math.isfinite(v) for v in after[0]["output_v"])
    assert ("alarm_cleared", "outputs_unconfirmed") in events
    # The log leaves the unknown outputs out (no key per pump), and every message still meets the channel's schema.
    with open(log, "rb") as f:
        cycles = [json.loads(m.data) for _, _, m in make_reader(f).iter_messages()]
    validator = jsonschema.Draft202012Validator(TOPICS["/qtsd/cycle"])
    for c in cycles:
        validator.validate(c)
    assert [c["mode"] for c in cycles[3:6]] == ["safe_unconfirmed"] * 3
    assert all(c["output_v"] == {} and c["pump_flow_m3s"] == {} for c in cycles[3:6])


@pytest.mark.slow
def test_the_daemon_on_an_unplugged_usb_4716_says_safe_unconfirmed_not_safe(tmp_path, region, daqnavi_library):
    region.set_description("USB-4716,BID#0")
    levels = build_controller(Config()).model.operating_levels_m
    region.serve([0, 1, 2, 3], [(4e-3 + 16e-3 * h / 0.25) * 220.0 for h in levels])  # the transmitters at h0
    config = tmp_path / "qtsd.toml"
    config.write_text(f'[driver]\nkind = "daqnavi"\nlibrary = "{daqnavi_library}"\ndevice = "USB-4716,BID#0"\n')
    d = DaemonProcess(tmp_path, config=str(config), speed=50.0, args=("--hil-dry-run",),
                      extra_env={"QTSD_DAQNAVI_REGION": str(region.path)})
    try:
        d.wait_ready()
        d.wait_plant_time(40.0)
        running_v = [region.s.ao_v[0], region.s.ao_v[1]]
        assert running_v[0] > 0.5  # pump A running
        region.s.vanished = 1  # unplugged: every call answers ErrorDeviceNotExist
        deadline = time.monotonic() + 5.0
        while (status := d.ctl({"cmd": "status"}))["output_mode"] != "safe_unconfirmed":
            assert time.monotonic() < deadline, status
            time.sleep(0.02)
        assert "outputs_unconfirmed" in status["alarms"] and status["pump_flow_m3s"] == [None, None]
        d.wait_plant_time(status["t_s"] + 20.0)
        d.stop()
    finally:
        d.kill()
    assert d.proc.returncode == 0, d.stderr()
    # The board still drives what it was last told: "0 V, safe" would have been false.
    assert [region.s.ao_v[0], region.s.ao_v[1]] == running_v
    log = read_log(d.log)
    unplugged = [c for c in log["/qtsd/cycle"] if c["fault"]]
    assert unplugged and all(c["mode"] == "safe_unconfirmed" for c in unplugged)
    assert all(all(map(math.isnan, c["output_v"])) for c in unplugged)  # unknown: left out of the log
    stop = events_of(log, "stop")
    assert stop and "safe_unconfirmed" in stop[-1]["detail"] and "outputs in the safe state" not in stop[-1]["detail"]


def test_outputs_known_to_hold_the_safe_state_stay_safe_while_writes_fail():
    # The safe state was written and acknowledged; writes of that same state then fail (the DAQ is
    # gone): the outputs still hold it, so it is `safe`. Asking for anything else is not confirmed.
    config = Config()
    clock = VirtualClock()
    driver = UnpluggableSim(DEFAULT_SCENARIO, config, clock)
    driver.open()
    cycle = ControlCycle(config, driver, build_controller(config))
    safe_v = [0.0, 0.0]  # safe flows 0: pumps off, driven at 0 V (qtsd.plant.signals.volts_for_flow)
    modes = []
    for k, (mode, unplugged) in enumerate([("auto", False), ("safe", False), ("safe", True), ("safe", True),
                                           ("auto", True), ("auto", False)]):
        clock.t_s = 4.0 * k
        driver.unplugged = unplugged
        r = cycle.run(clock.t_s, SETPOINT_M, mode).record
        modes.append(r["mode"])
        if k in (2, 3):
            assert r["output_v"] == safe_v and "outputs_unconfirmed" not in r["alarms"] and r["fault"]
        if k == 4:
            assert all(math.isnan(v) for v in r["output_v"]) and "outputs_unconfirmed" in r["alarms"]
    assert modes == ["auto", "safe", "safe", "safe", "safe_unconfirmed", "auto"]
