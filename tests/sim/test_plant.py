"""`qtsd plant --pty`: the simulated plant behind emulated ADAM modules, driven from another process.

Expected numbers: empty tanks read 4 mA = 0 m through the transmitters
(0-0.25 m) and the 4017+'s +dd.ddd mA format (1 uA = 16 um); a pump
drive of V volts gives 4e-6 (V - 0.5) m^3/s.
"""

import json
import os
import signal
import subprocess
import sys
import time

import pytest
from mcap.reader import make_reader

from drivers import DriverError, make_driver
from helpers import warm
from qtsd.config import Config, parse_config
from qtsd.recording.reader import to_record
from qtsd.plant.signals import convert_channels

pytestmark = pytest.mark.slow  # starts processes or waits on the wall clock (tests/helpers/lanes.py)

SCENARIO = """
duration_s = 60.0
[plant]
gamma_a = 0.40
gamma_b = 0.35
initial_levels_m = [0.0, 0.0, 0.0, 0.0]   # empty tanks stay empty until a pump runs: no race with the clock
[[setpoint]]
at_s = 0.0
h2_m = 0.0935
h4_m = 0.0675
"""


def start_plant(tmp_path, *extra):
    scenario = tmp_path / "scenario.toml"
    scenario.write_text(SCENARIO)
    proc = warm.popen(  # forked from the warm interpreter (tests/helpers/warm.py)
        [sys.executable, "-m", "qtsd.cli", "plant", "--pty", str(scenario), *extra],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=warm.default_env(),
    )
    path = proc.stdout.readline().strip()
    assert path.startswith("/dev/pts/"), proc.stderr.read()
    proc.stdout.readline()  # the description line
    return proc, path


def test_plant_serves_true_levels_takes_pump_drives_logs_and_unplugs(tmp_path):
    link = tmp_path / "ttyPLANT"
    os.symlink("/dev/pts/does-not-exist", link)  # left by a plant that was killed: replaced on start
    log = tmp_path / "plant.mcap"
    proc, path = start_plant(tmp_path, "--link", str(link), "--log", str(log))
    try:
        assert os.path.realpath(link) == path
        driver = make_driver(parse_config({"driver": {"kind": "adam", "port": str(link), "timeout_s": 0.5}}))
        driver.open()
        levels = convert_channels(driver.read_channels_v(), Config().sensors).levels_m
        assert levels == pytest.approx([0.0, 0.0, 0.0, 0.0], abs=1e-4)
        driver.write_outputs_v([2.5, 2.375])
        time.sleep(1.5)
        later = convert_channels(driver.read_channels_v(), Config().sensors).levels_m
        # Tank 1 is fed 0.6 x 8e-6 m^3/s over 0.0033 m^2: 1.45 mm/s while it is nearly empty.
        assert later[0] > 0.5e-3
    finally:
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=10) == 0, proc.stderr.read()
    with pytest.raises(DriverError, match=r"^adam: "):
        driver.read_channels_v()  # the plant stopped: the line is gone
    driver.close()
    assert not link.exists()  # the plant removes its link when it stops
    with open(log, "rb") as f:
        msgs = [to_record(c.topic, json.loads(m.data)) for _, c, m in make_reader(f).iter_messages()
                if c.topic == "/qtsd/sim/plant"]
    assert len(msgs) >= 2
    assert msgs[0]["levels_m"] == [0.0, 0.0, 0.0, 0.0]
    assert msgs[-1]["flow_m3s"] == pytest.approx([8e-6, 7.5e-6], rel=1e-3)


def test_plant_refuses_a_missing_port_with_one_line(tmp_path):
    scenario = tmp_path / "scenario.toml"
    scenario.write_text(SCENARIO)
    r = warm.run([sys.executable, "-m", "qtsd.cli", "plant", "--port", str(tmp_path / "ttyNONE"), str(scenario)],
                 capture_output=True, text=True, env=warm.default_env(), timeout=60)
    assert r.returncode == 2
    assert r.stderr.count("\n") == 1 and "ttyNONE: cannot open the serial port" in r.stderr
