"""`qtsd run` on the ctypes drivers: the daemon as a subprocess loads the C double of libcomedi /
libbiodaq, and this test is the plant on the other side of the double's pins.

A thread here runs the simulated plant (the paper's Table II mismatch) on the daemon's plant clock,
100x faster than real time: it serves the plant's shunt volts to the double's inputs and drives the
plant's pumps with the volts the daemon wrote to the double's outputs.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from helpers.loop import PAPER_PLANT
from drivers.sim import SimDriver
from qtsd.config import Config, DriverSection
from qtsd.scenario import parse_scenario
from helpers.service_harness import DaemonProcess, read_log

pytestmark = pytest.mark.slow  # starts processes or waits on the wall clock (tests/helpers/lanes.py)

SPEED = 100.0
SETPOINT_M = (0.0935, 0.0675)


class PlantAtThePins(threading.Thread):
    def __init__(self, region, input_channels, output_channels):
        super().__init__(daemon=True)
        self.region, self.inputs, self.outputs = region, input_channels, output_channels
        self.t0 = time.monotonic()
        scenario = parse_scenario({"duration_s": 1e6, "plant": PAPER_PLANT})
        self.plant = SimDriver(scenario, Config().model_copy(update={"driver": DriverSection(adc_bits=24)}),
                               self.t_s)
        self.plant.open()
        self.history = []
        self.stopping = False
        self._serve()

    def t_s(self) -> float:
        return (time.monotonic() - self.t0) * SPEED

    def _serve(self) -> None:
        self.region.serve(self.inputs, self.plant.read_channels_v())

    def run(self) -> None:
        while not self.stopping:
            self.plant.write_outputs_v([self.region.s.ao_v[ch] for ch in self.outputs])
            self._serve()
            self.history.append((self.t_s(), self.plant.plant_state()["levels_m"]))
            time.sleep(0.001)


@pytest.mark.parametrize("kind", ["comedi", "daqnavi"])
def test_the_daemon_tracks_a_setpoint_through_each_ctypes_driver(kind, tmp_path, region, comedi_library,
                                                                  daqnavi_library):
    extra_env = {}
    if kind == "comedi":
        driver = f'kind = "comedi"\nlibrary = "{comedi_library}"\ndevice = "{region.path}"\n'
    else:
        region.set_description("USB-4716,BID#0")
        extra_env["QTSD_DAQNAVI_REGION"] = str(region.path)
        driver = f'kind = "daqnavi"\nlibrary = "{daqnavi_library}"\ndevice = "USB-4716,BID#0"\n'
    config = tmp_path / "qtsd.toml"
    config.write_text(f"[driver]\n{driver}\n[service]\ninitial_setpoint_m = [{SETPOINT_M[0]}, {SETPOINT_M[1]}]\n")
    plant = PlantAtThePins(region, [0, 1, 2, 3], [0, 1])
    plant.start()
    d = DaemonProcess(tmp_path, config=str(config), speed=SPEED, args=("--hil-dry-run",), extra_env=extra_env)
    try:
        d.wait_ready()
        d.wait_plant_time(700)
        t_stop = plant.t_s()  # the plant's clock (it started before the daemon); after this the pumps stop
        d.stop()
    finally:
        d.kill()
        plant.stopping = True
        plant.join()
    assert d.proc.returncode == 0, d.stderr()
    cycles = read_log(d.log)["/qtsd/cycle"]
    assert all(c["fault"] is None and c["mode"] == "auto" for c in cycles)
    last = np.array([h for t, h in plant.history if t_stop - 100 <= t <= t_stop])
    assert np.abs(last[:, 1] - SETPOINT_M[0]).mean() < 0.5e-3 and np.abs(last[:, 3] - SETPOINT_M[1]).mean() < 0.5e-3
