"""The [driver] table: one kind per driver, validated with messages that name the key; the factory."""

from pathlib import Path

import pytest

from drivers import make_driver
from drivers.adam import AdamDriver
from drivers.comedi import ComediDriver
from drivers.daqnavi import DaqNaviDriver
from drivers.oversampling import Oversampled
from qtsd.config import ConfigError, DriverSection, load_config, parse_config
from qtsd.errors import QtsdError

CONFIG_DIR = Path(__file__).resolve().parents[1] / "config"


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


def test_make_driver_refuses_the_sim_kind_with_a_reason():
    with pytest.raises(QtsdError, match="built by the caller with a scenario and a clock"):
        make_driver(parse_config({}))
