"""drivers.comedi against a C double of comedilib compiled by the test (tests/helpers/comedi_double.c).

The double is a PCI-1716-like board: subdevice 0 DIO, 1 analog input with
the nine PCI-1716 ranges and a 16-bit ADC, 2 analog output (0-5, 0-10, +-5,
+-10 V), 16 bit. Expected values: one ADC code over 0-5 V is 5/65535 V; the
4-20 mA transmitters across 220 ohm give 0.88-4.40 V.
"""

import errno
import math

import pytest

from drivers import DriverError, make_driver
from qtsd.config import Config, parse_config
from qtsd.plant.signals import FAILED, convert_channels

CODE_V = 5.0 / 65535
CHANNELS = [3, 5, 7, 9]


def config_for(region, library, **driver):
    return parse_config({"driver": {"kind": "comedi", "device": str(region.path), "library": str(library),
                                    "input_channels": CHANNELS, **driver}})


@pytest.fixture
def driver(region, comedi_library):
    d = make_driver(config_for(region, comedi_library))
    d.open()
    yield d
    d.close()


def test_reads_the_four_configured_channels_in_the_narrowest_range(driver, region):
    region.serve(CHANNELS, [0.88, 2.64, 4.40, 1.76])  # 4, 12, 20 and 8 mA
    v = driver.read_channels_v()
    assert v == pytest.approx([0.88, 2.64, 4.40, 1.76], abs=CODE_V / 2 + 1e-12)
    # 0-5 V (index 6) is the narrowest of the board's ranges that covers 0..5 V; +-5 V is twice as wide.
    assert [region.s.ai_range[ch] for ch in CHANNELS] == [6, 6, 6, 6]
    assert convert_channels(v, Config().sensors).levels_m == pytest.approx([0.0, 0.125, 0.25, 0.0625], abs=1e-4)


def test_a_lower_input_max_picks_a_narrower_range(region, comedi_library):
    d = make_driver(config_for(region, comedi_library, input_max_v=2.5))
    d.open()
    region.serve(CHANNELS, [1.0] * 4)
    assert d.read_channels_v() == pytest.approx([1.0] * 4, abs=2.5 / 65535)
    assert region.s.ai_range[CHANNELS[0]] == 7  # 0-2.5 V
    d.close()


def test_writes_the_pump_drive_volts_as_codes_of_the_0_to_5_v_range(driver, region):
    driver.write_outputs_v([2.5, 1.25])
    assert region.s.ao_range[0] == 0 and region.s.ao_range[1] == 0  # 0-5 V covers the pumps' 0-5 V
    assert list(region.s.ao_raw[:2]) == [32768, 16384]  # 2.5/5 and 1.25/5 of 65535, rounded
    assert list(region.s.ao_v[:2]) == pytest.approx([2.5, 1.25], abs=CODE_V)
    driver.write_outputs_v([7.0, -1.0])  # beyond the range: the DAC's end codes, never a wrapped value
    assert list(region.s.ao_raw[:2]) == [65535, 0]


def test_a_saturated_adc_reads_nan_and_fails_the_ne43_check(driver, region):
    region.serve(CHANNELS, [6.0, -0.2, 2.64, 2.64])
    v = driver.read_channels_v()
    assert math.isnan(v[0]) and math.isnan(v[1]) and v[2] == pytest.approx(2.64, abs=CODE_V)
    assert convert_channels(v, Config().sensors).status[:2] == (FAILED, FAILED)


def test_an_injected_error_names_driver_device_and_code_then_reads_recover(driver, region):
    region.serve(CHANNELS, [2.64] * 4)
    region.fail(at_io=2, code=errno.EIO)  # the second channel's read of the next cycle
    with pytest.raises(DriverError) as e:
        driver.read_channels_v()
    msg = str(e.value)
    assert msg.startswith("comedi: ") and str(region.path) in msg
    assert f"comedi error {errno.EIO}" in msg and "Input/output error" in msg and "input channel 5" in msg
    assert driver.read_channels_v() == pytest.approx([2.64] * 4, abs=CODE_V)


def test_missing_library_device_node_and_wrong_subdevice_each_give_one_clear_error(region, comedi_library, tmp_path):
    d = make_driver(config_for(region, tmp_path / "libcomedi.so.0"))
    with pytest.raises(DriverError, match=r"^comedi: .*cannot load .*libcomedi\.so\.0.*libcomedi0"):
        d.open()
    d = make_driver(parse_config({"driver": {"kind": "comedi", "device": str(tmp_path / "comedi9"),
                                             "library": str(comedi_library)}}))
    with pytest.raises(DriverError, match=r"^comedi: .*comedi9: cannot open the device: No such file or directory"):
        d.open()
    d = make_driver(config_for(region, comedi_library, input_subdevice=0))
    with pytest.raises(DriverError, match="subdevice 0 is not an analog input subdevice"):
        d.open()
    d.close()  # safe after a failed open


def test_oversampling_reads_each_channel_n_times_and_records_the_cost(region, comedi_library):
    d = make_driver(config_for(region, comedi_library, oversampling=5, oversampling_filter="median"))
    d.open()
    region.serve(CHANNELS, [2.64] * 4)
    before = region.s.ai_reads
    assert d.read_channels_v() == pytest.approx([2.64] * 4, abs=CODE_V)
    assert region.s.ai_reads - before == 20  # 5 reads x 4 channels
    assert d.last_read_s > 0.0
    d.close()
