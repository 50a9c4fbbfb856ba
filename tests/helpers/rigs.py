"""Each driver on its bench, behind one interface, for the driver contract (tests/drivers/test_driver_contract.py).

A rig owns what sits at the driver's pins: the C double's shared region
(daqnavi, comedi), the emulated ADAM modules behind a real pty (adam), the
simulated tanks (sim). The contract test only talks to this interface:

    make()            the driver under test, from drivers.make_driver, not opened
    serve(volts4)     put these voltages at the four inputs
    written_v()       the two output voltages at the pins now
    fail_next_read()  make the device fail the next read; fail_next_write() likewise (None: it cannot)
    unplug(), replug()  the device goes away and comes back (None where it cannot)
    close()           tear the bench down

``code_v`` is one step of the inputs' converter (a read is within it),
``unplugged`` and ``unplugged_open`` the causes a read and an open name
while the device is gone.
"""

from __future__ import annotations

import errno
import os
import time
from pathlib import Path

from drivers import make_driver
from drivers.adam_emulator import Adam4017, Adam4024, AdamBus, BusServer, PtyPort
from qtsd.config import parse_config
from qtsd.scenario import parse_scenario

SHUNT_OHM = 220.0
# 4, 12, 16 and 8 mA across 220 ohm; levels 0, 0.125, 0.1875 and 0.0625 m of the default 0-0.25 m span,
# all below the 0.20 m tank top so that the simulated tanks can hold them.
CONTRACT_INPUTS_V = (0.88, 2.64, 3.52, 1.76)


class AdamBench:
    """The ADAM-4017+ and ADAM-4024 on one bus behind a pty, served by a thread."""

    def __init__(self, checksum_on=False, in_addr=1, out_addr=2, dialect="X0X1"):
        self.currents_ma = [4.0, 12.0, 20.0, 8.0, 0.0, 0.0, 0.0, 0.0]
        self.ai = Adam4017(in_addr, lambda: self.currents_ma)
        self.ao = Adam4024(out_addr, now=time.monotonic(), watchdog_dialect=dialect)
        self.bus = AdamBus([self.ai, self.ao], checksum=checksum_on)
        self.pty = PtyPort()
        self.server = BusServer(self.bus, self.pty.master_fd).start()

    def unplug(self):
        self.server.stop()
        self.pty.close()


def point_link(link: Path, target: str) -> None:
    """Make ``link`` name ``target`` in one rename, as udev re-creates a /dev/serial/by-id link."""
    tmp = link.with_name(link.name + ".new")
    os.symlink(target, tmp)
    os.replace(tmp, link)


class DaqNaviRig:
    kind, hardware = "daqnavi", True
    code_v = 5.0 / 65535  # 16 bits over 0-5 V
    unplugged = r"ErrorDeviceNotExist \(0xE0000015\)"
    unplugged_open = r"cannot open the device for its analog inputs: ErrorDeviceNotExist.*plugged in"
    DEVICE = "USB-4716,BID#0"

    def __init__(self, region, library, monkeypatch):
        self.region = region
        region.set_description(self.DEVICE)
        monkeypatch.setenv("QTSD_DAQNAVI_REGION", str(region.path))
        self.config = parse_config({"driver": {"kind": "daqnavi", "device": self.DEVICE, "library": str(library)}})

    def make(self):
        return make_driver(self.config)

    def serve(self, volts):
        self.region.serve([0, 1, 2, 3], volts)

    def written_v(self):
        return tuple(self.region.s.ao_v[:2])

    def fail_next_read(self):
        self.region.fail(at_io=1, code=0xE000001C)  # ErrorDeviceIoTimeOut (bdaqctrl.h)

    fail_next_write = fail_next_read

    def unplug(self):
        self.region.s.vanished = 1

    def replug(self):
        self.region.s.vanished = 0

    def close(self):
        pass


class ComediRig(DaqNaviRig):
    kind = "comedi"
    unplugged = "No such device"
    unplugged_open = r"cannot open the device: No such device"
    CHANNELS = [3, 5, 7, 9]

    def __init__(self, region, library):
        self.region = region
        self.config = parse_config({"driver": {"kind": "comedi", "device": str(region.path), "library": str(library),
                                               "input_channels": self.CHANNELS}})

    def serve(self, volts):
        self.region.serve(self.CHANNELS, volts)

    def fail_next_read(self):
        self.region.fail(at_io=1, code=errno.EIO)

    fail_next_write = fail_next_read


class AdamRig:
    kind, hardware = "adam", True
    code_v = 0.5e-6 * SHUNT_OHM  # the emulator's +dd.ddd mA
    unplugged = r"serial I/O failed|no valid reply"
    unplugged_open = r"cannot open the serial port|no valid reply"
    RETRIES = 2

    def __init__(self, tmp_path):
        self.link = tmp_path / "ttyQTSD"  # the driver opens a link, so that a new pty can stand behind it
        self.bench = AdamBench()
        point_link(self.link, self.bench.pty.slave_path)
        # 0.25 s is far longer than a pty round trip, so that a busy shared machine causes no spurious retries.
        self.config = parse_config({"driver": {"kind": "adam", "port": str(self.link), "timeout_s": 0.25,
                                               "retries": self.RETRIES}})
        self._plugged = True

    def make(self):
        return make_driver(self.config)

    def serve(self, volts):
        self.bench.currents_ma[:4] = [v / SHUNT_OHM * 1e3 for v in volts]

    def written_v(self):
        return tuple(self.bench.ao.outputs_v[:2])

    def fail_next_read(self):
        self.bench.bus.drop_replies = self.RETRIES + 1  # every try of the next exchange times out

    fail_next_write = fail_next_read

    def unplug(self):
        self.bench.unplug()
        self._plugged = False

    def replug(self):
        currents = list(self.bench.currents_ma)
        self.bench = AdamBench()
        self.bench.currents_ma[:] = currents
        point_link(self.link, self.bench.pty.slave_path)
        self._plugged = True

    def close(self):
        if self._plugged:
            self.bench.unplug()


class SimRig:
    """The simulated DAQ: its "pins" are the tanks (levels through the transmitters) and the pumps (flows)."""

    kind, hardware = "sim", False
    code_v = 5.0 / 2 ** 16  # the sim section's default ADC: 16 bits over 0-5 V
    DAQ_ERROR_AT_S, DAQ_ERROR_S = 100.0, 10.0
    fail_next_write = unplug = replug = None  # its daq_error fails reads only (docs/scenarios.md); it has no cable

    def __init__(self):
        self.config = parse_config({})
        self.scenario = parse_scenario({"plant": {"sensor_noise_std_m": 0.0}, "event": [
            {"kind": "daq_error", "at_s": self.DAQ_ERROR_AT_S, "duration_s": self.DAQ_ERROR_S}]})
        self.now_s = 0.0
        self._times_s: list[float] = []
        self.driver = None

    def _clock(self) -> float:
        return self._times_s.pop(0) if self._times_s else self.now_s

    def make(self):
        self.driver = make_driver(self.config, self.scenario, self._clock)
        return self.driver

    def serve(self, volts):
        # The tanks at the levels whose transmitter currents (4-20 mA over the span) make these volts.
        s = self.config.sensors
        self.driver.plant_truth()  # the plant advanced to the clock first, so that nothing moves the new levels
        self.driver.plant.levels_m = tuple(
            lo + (v / s.shunt_resistance_ohm - 4e-3) / 16e-3 * (hi - lo)
            for v, lo, hi in zip(volts, s.level_at_4ma_m, s.level_at_20ma_m))

    def written_v(self):
        # The pump drive volts back from the true flows, by the default pump (4e-6 m3/s per V above 0.5 V).
        p = self.config.pumps
        return tuple(q / k + v0 if q > 0 else 0.0 for q, k, v0 in
                     zip(self.driver.plant_truth()["flow_m3s"], p.flow_per_volt_m3s, p.zero_flow_voltage_v))

    def fail_next_read(self):
        # The next reading falls in the daq_error window; the ones after it are past the window.
        self._times_s = [self.DAQ_ERROR_AT_S + self.DAQ_ERROR_S / 2]
        self.now_s = self.DAQ_ERROR_AT_S + 2 * self.DAQ_ERROR_S

    def close(self):
        pass
