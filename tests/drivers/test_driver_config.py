"""The [driver] table: one kind per driver, validated with messages that name the key; the factory."""

import subprocess
import sys
from pathlib import Path
from typing import Literal

import pytest

from drivers import REGISTRY, driver_section, make_driver
from drivers.adam import AdamDriver
from drivers.comedi import ComediDriver
from drivers.daqnavi import DaqNaviDriver
from drivers.oversampling import Oversampled
from drivers.sim import SimDriver
from qtsd.config import DRIVER_KINDS, ConfigError, DriverSection, load_config, parse_config
from qtsd.scenario import DEFAULT_SCENARIO
from qtsd.section import BaseDriverSection

CONFIG_DIR = Path(__file__).resolve().parents[2] / "config"


@pytest.mark.parametrize("name, kind, cls", [
    ("lab-daqnavi.toml", "daqnavi", DaqNaviDriver),
    ("lab-comedi.toml", "comedi", ComediDriver),
    ("lab-adam.toml", "adam", AdamDriver),
])
def test_each_shipped_hardware_config_validates_and_builds_its_driver(name, kind, cls):
    config = load_config(CONFIG_DIR / name)
    assert config.driver.kind == kind
    driver = make_driver(config)
    inner = driver.inner if isinstance(driver, Oversampled) else driver
    assert isinstance(inner, cls)


def test_every_shipped_config_loads():
    names = sorted(p.name for p in CONFIG_DIR.glob("*.toml"))
    assert {"sim.toml", "lab.toml", "lab-daqnavi.toml", "lab-comedi.toml", "lab-adam.toml"} <= set(names)
    for name in names:
        load_config(CONFIG_DIR / name)


def test_a_driver_table_without_kind_is_still_the_simulated_daq():
    assert parse_config({"driver": {"adc_bits": 12}}).driver == DriverSection(adc_bits=12)


def test_an_unknown_kind_names_the_key_and_the_choices():
    with pytest.raises(ConfigError) as e:
        parse_config({"driver": {"kind": "usb4716"}}, "lab.toml")
    assert str(e.value) == ("lab.toml: `driver.kind` = 'usb4716': unknown driver kind; "
                            "use one of sim, daqnavi, comedi, adam")


def test_keys_of_another_kind_are_unknown_keys_at_their_own_path():
    with pytest.raises(ConfigError, match=r"^x: unknown key `driver.port`$"):
        parse_config({"driver": {"kind": "comedi", "port": "/dev/ttyUSB0"}}, "x")
    with pytest.raises(ConfigError, match=r"^x: unknown key `driver.adc_bits`$"):
        parse_config({"driver": {"kind": "adam", "adc_bits": 16}}, "x")


@pytest.mark.parametrize("driver, what", [
    ({"kind": "adam", "input_address": 3, "output_address": 3}, "must differ"),
    ({"kind": "adam", "baudrate": 9601}, "driver.baudrate"),
    ({"kind": "adam", "input_channels": [0, 1, 2, 8]}, r"driver.input_channels.3"),
    ({"kind": "daqnavi", "output_channels": [1, 1]}, "output_channels must be distinct"),
    ({"kind": "daqnavi", "input_range": "4-20mA"}, "driver.input_range"),
    ({"kind": "comedi", "oversampling": 0}, "driver.oversampling"),
    ({"kind": "comedi", "oversampling_filter": "mode"}, "driver.oversampling_filter"),
])
def test_bad_driver_settings_are_refused_by_key(driver, what):
    with pytest.raises(ConfigError, match=what):
        parse_config({"driver": driver})


def test_make_driver_refuses_the_sim_kind_without_its_scenario_and_clock():
    with pytest.raises(ValueError, match=r"needs the loaded scenario and the loop's clock .*not given: scenario, clock$"):
        make_driver(parse_config({}))
    with pytest.raises(ValueError, match=r"not given: clock$"):
        make_driver(parse_config({}), DEFAULT_SCENARIO)


def test_make_driver_builds_the_simulated_daq_in_place_of_a_hardware_one_only_when_asked():
    lab = load_config(CONFIG_DIR / "lab-adam.toml")
    dry = make_driver(lab, DEFAULT_SCENARIO, lambda: 0.0, kind="sim")
    assert isinstance(dry, SimDriver) and dry.input_resolution_v == 5.0 / 2 ** 16  # the sim section's default ADC
    with pytest.raises(ValueError, match="kind 'comedi' needs its own \\[driver\\] table; this configuration's is 'adam'"):
        make_driver(lab, kind="comedi")


def test_every_registered_section_is_a_driver_section_whose_kind_is_its_name():
    for kind in REGISTRY:
        section = driver_section(kind)
        assert issubclass(section, BaseDriverSection)
        assert section.model_fields["kind"].annotation == Literal[kind]
    assert DRIVER_KINDS == tuple(REGISTRY)


@pytest.mark.slow
def test_the_sections_and_the_drivers_import_in_either_order_without_a_cycle():
    # qtsd.config imports every driver module for its section; a driver module importing qtsd.config
    # or qtsd.scenario at its top would fail one of these orders.
    for first in ["drivers.sim", "drivers.adam", "drivers.comedi", "drivers.daqnavi", "qtsd.scenario", "qtsd.config"]:
        out = subprocess.run([sys.executable, "-c", f"import {first}, qtsd.config, drivers.sim"], capture_output=True,
                             text=True, timeout=60)
        assert out.returncode == 0, (first, out.stderr)


LOOPBACK_DRIVER = '''
from typing import Literal

from drivers.base import Driver
from drivers.hardware import HardwareDriverSection


class LoopbackDriverSection(HardwareDriverSection):
    kind: Literal["loopback"]
    gain: float = 1.0


class LoopbackDriver(Driver):
    name = "loopback"

    def __init__(self, gain):
        self.gain, self.out = gain, (0.0, 0.0)

    def open(self):
        pass

    def close(self):
        pass

    def read_channels_v(self):
        return (self.out[0] * self.gain, self.out[1] * self.gain, 0.0, 0.0)

    def write_outputs_v(self, volts):
        self.out = tuple(volts)


def build(config, scenario, clock):
    return LoopbackDriver(config.driver.gain)
'''

REGISTER_AND_USE = '''
import drivers
drivers.REGISTRY["loopback"] = ("loopback_driver", "LoopbackDriverSection")
from qtsd.config import ConfigError, parse_config
d = drivers.make_driver(parse_config({"driver": {"kind": "loopback", "gain": 2.0, "oversampling": 3}}))
d.open(); d.write_outputs_v([1.0, 2.0])
print(type(d).__name__, d.read_channels_v(), d.last_read_s > 0)
for bad in ({"kind": "loopback", "gain": "2"}, {"kind": "nope"}):
    try:
        parse_config({"driver": bad}, "lab.toml")
    except ConfigError as e:
        print(e)
'''


@pytest.mark.slow
def test_a_new_driver_is_one_module_and_one_registry_line(tmp_path):
    (tmp_path / "loopback_driver.py").write_text(LOOPBACK_DRIVER)
    root = Path(__file__).resolve().parents[2]
    out = subprocess.run([sys.executable, "-c", REGISTER_AND_USE], capture_output=True, text=True, timeout=60,
                         env={"PATH": "/usr/bin:/bin", "PYTHONPATH": f"{root}:{tmp_path}"})
    assert out.returncode == 0, out.stderr
    assert out.stdout.splitlines() == [
        "Oversampled (2.0, 4.0, 0.0, 0.0) True",  # a hardware section: oversampled and timed like the others
        "lab.toml: `driver.gain` = '2': Input should be a valid number",  # strict like every section
        "lab.toml: `driver.kind` = 'nope': unknown driver kind; use one of sim, daqnavi, comedi, adam, loopback",
    ]
