"""drivers.daqnavi against a C double of DAQNavi's libbiodaq.so compiled by the test.

The double (tests/helpers/daqnavi_double.c) exports the functions Advantech's
Python wrapper binds, with their signatures, for a USB-4716-like device with
16-bit converters; the device present is the description the test writes.
One ADC code over 0-5 V is 5/65535 V; 4-20 mA across 220 ohm is 0.88-4.40 V.
"""

import math

import pytest

from helpers.loop import run_closed_loop
from helpers.shared import build_double
from drivers import DriverError, make_driver
from drivers.daqnavi import ERROR_NAMES
from qtsd.config import Config, parse_config
from qtsd.errors import ConfigError
from qtsd.plant.signals import convert_channels

CODE_V = 5.0 / 65535
DEVICE = "USB-4716,BID#0"
V_0TO5 = 8  # DAQNavi ValueRange code of 0-5 V


@pytest.fixture
def device(region, monkeypatch):
    region.set_description(DEVICE)
    monkeypatch.setenv("QTSD_DAQNAVI_REGION", str(region.path))
    return region


def config_for(library, **driver):
    return parse_config({"driver": {"kind": "daqnavi", "device": DEVICE, "library": str(library), **driver}})


@pytest.fixture
def driver(device, daqnavi_library):
    d = make_driver(config_for(daqnavi_library))
    d.open()
    yield d
    d.close()


def test_reads_four_channels_in_one_call_with_the_configured_value_range(device, daqnavi_library):
    d = make_driver(config_for(daqnavi_library, input_channels=[2, 4, 3, 5]))
    d.open()
    device.serve([2, 4, 3, 5], [0.88, 2.64, 4.40, 1.76])
    reads = device.s.ai_reads
    v = d.read_channels_v()
    assert v == pytest.approx([0.88, 2.64, 4.40, 1.76], abs=CODE_V / 2 + 1e-12)
    assert device.s.ai_reads - reads == 1  # one ReadAny for all four
    assert [device.s.ai_range[ch] for ch in (2, 3, 4, 5)] == [V_0TO5] * 4
    assert convert_channels(v, Config().sensors).levels_m == pytest.approx([0.0, 0.125, 0.25, 0.0625], abs=1e-4)
    d.close()


def test_writes_both_pumps_and_clamps_to_the_output_range(driver, device):
    driver.write_outputs_v([2.5, 1.25])
    assert list(device.s.ao_v[:2]) == [2.5, 1.25]
    assert list(device.s.ao_range[:2]) == [V_0TO5, V_0TO5]
    driver.write_outputs_v([6.0, -1.0])  # the double refuses out-of-range volts: the driver must clamp
    assert list(device.s.ao_v[:2]) == [5.0, 0.0]


def test_swapped_outputs_go_to_the_right_pumps(device, daqnavi_library):
    d = make_driver(config_for(daqnavi_library, output_channels=[1, 0]))
    d.open()
    d.write_outputs_v([2.0, 3.0])  # pump A on AO1, pump B on AO0
    assert list(device.s.ao_v[:2]) == [3.0, 2.0]
    d.close()


def test_saturated_input_reads_nan(driver, device):
    device.serve([0, 1, 2, 3], [5.5, 2.64, 2.64, 2.64])
    assert math.isnan(driver.read_channels_v()[0])


def test_vendor_error_code_is_named_and_the_next_read_recovers(driver, device):
    device.serve([0, 1, 2, 3], [2.64] * 4)
    device.fail(at_io=1, code=0xE0000008)
    with pytest.raises(DriverError) as e:
        driver.read_channels_v()
    assert str(e.value) == f"daqnavi: {DEVICE}: TInstantAiCtrl_ReadAny failed: ErrorFuncNotSpted (0xE0000008)"
    device.fail(at_io=1, code=0xE0000123)
    with pytest.raises(DriverError, match=r"WriteAny failed: unknown error code \(0xE0000123\)"):
        driver.write_outputs_v([1.0, 1.0])
    assert driver.read_channels_v() == pytest.approx([2.64] * 4, abs=CODE_V)


# ErrorCode values of DAQNavi's bdaqctrl.h (DAQNavi 4.0, MasterXuBoya/Mul-PopWil include/bdaqctrl.h,
# typedef enum ErrorCode; the same in Advantech's Python wrapper Automation/BDaq/__init__.py,
# EduCatCode/Advantech_iDAQ). A USB cable pull shows up as the first three.
USB_FAULTS = {0xE0000019: "ErrorFuncBusy", 0xE000001C: "ErrorDeviceIoTimeOut",
              0xE0000023: "ErrorDeviceCommunicationFailed"}
NEWER_CODE = (0xE0000027, "ErrorDeviceNotFusionable")  # later than the 4.0 header; only the double's library knows it


def _read_error(driver, device, code) -> str:
    device.fail(at_io=1, code=code)
    with pytest.raises(DriverError) as e:
        driver.read_channels_v()
    return str(e.value)


def test_usb_fault_codes_are_named_by_the_library(driver, device):
    for code, name in USB_FAULTS.items():
        assert _read_error(driver, device, code) == \
            f"daqnavi: {DEVICE}: TInstantAiCtrl_ReadAny failed: {name} (0x{code:08X})"
    code, name = NEWER_CODE  # a name only AdxEnumToString can give: the library was asked
    assert _read_error(driver, device, code).endswith(f"failed: {name} (0x{code:08X})")
    assert _read_error(driver, device, 0xE0000123).endswith("failed: unknown error code (0xE0000123)")


@pytest.fixture(scope="module")
def library_without_enum_to_string(tmp_path_factory):
    return build_double("daqnavi_double.c", tmp_path_factory.mktemp("daqnavi-old"), "libbiodaq.so",
                        defines=["QTSD_NO_ENUM_TO_STRING"])


def test_a_library_without_AdxEnumToString_drives_the_device_and_names_codes_from_the_header(
        device, library_without_enum_to_string):
    d = make_driver(config_for(library_without_enum_to_string))
    d.open()
    device.serve([0, 1, 2, 3], [2.64] * 4)
    assert d.read_channels_v() == pytest.approx([2.64] * 4, abs=CODE_V)
    for code, name in USB_FAULTS.items():
        assert _read_error(d, device, code).endswith(f"failed: {name} (0x{code:08X})")
    code, _ = NEWER_CODE
    assert _read_error(d, device, code).endswith(f"failed: unknown error code (0x{code:08X})")
    device.s.vanished = 1
    d.close()
    with pytest.raises(DriverError, match=r"analog inputs: ErrorDeviceNotExist \(0xE0000015\)"):
        d.open()


def test_the_fallback_table_holds_every_code_of_the_header():
    assert len(ERROR_NAMES) == 53  # 13 warnings from 0xA0000000, 39 errors from 0xE0000000, ErrorUndefined
    assert len(set(ERROR_NAMES.values())) == 53
    for code, name in {**USB_FAULTS, 0xA0000000: "WarningIntrNotAvailable", 0xA000000C: "WarningProfileNotValid",
                       0xE0000000: "ErrorHandleNotValid", 0xE0000015: "ErrorDeviceNotExist",
                       0xE0000026: "ErrorPropAllFailed", 0xE000FFFF: "ErrorUndefined"}.items():
        assert ERROR_NAMES[code] == name
    assert all(name.startswith("Warning") == (code < 0xC0000000) for code, name in ERROR_NAMES.items())


def test_a_warning_code_is_not_a_failure(driver, device):
    device.serve([0, 1, 2, 3], [2.64] * 4)
    device.fail(at_io=1, code=0xA0000001)  # WarningParamOutOfRange: the call still delivered its data
    assert driver.read_channels_v() == pytest.approx([2.64] * 4, abs=CODE_V)


def test_an_unplugged_device_takes_no_safe_state_write_and_its_outputs_hold(driver, device):
    # docs/safety.md, "When the DAQ is lost": no DAQNavi call reaches a vanished device, and nothing in
    # the API (bdaqctrl.h) makes the board drop its outputs; the double's AOs keep their value.
    device.serve([0, 1, 2, 3], [2.64] * 4)
    driver.write_outputs_v([3.0, 2.0])
    device.s.vanished = 1
    with pytest.raises(DriverError, match="ReadAny failed: ErrorDeviceNotExist"):
        driver.read_channels_v()
    with pytest.raises(DriverError, match="WriteAny failed: ErrorDeviceNotExist"):
        driver.write_outputs_v([0.0, 0.0])  # the cycle's safe state
    assert list(device.s.ao_v[:2]) == [3.0, 2.0]


def test_wrong_description_missing_library_and_missing_channel(device, daqnavi_library, tmp_path):
    d = make_driver(parse_config({"driver": {"kind": "daqnavi", "device": "USB-4716,BID#1",
                                             "library": str(daqnavi_library)}}))
    with pytest.raises(DriverError, match=r"^daqnavi: USB-4716,BID#1: cannot open the device .*ErrorDeviceNotExist"):
        d.open()
    d = make_driver(config_for(tmp_path / "libbiodaq.so"))
    with pytest.raises(DriverError, match=r"^daqnavi: USB-4716,BID#0: cannot load .*DAQNavi"):
        d.open()
    d = make_driver(config_for(daqnavi_library, output_channels=[0, 3]))
    with pytest.raises(DriverError, match="has 2 analog output channels, channel 3 does not exist"):
        d.open()


# The heartbeat line for a watchdog relay (docs/safety.md, "When the DAQ is lost"). The double has the
# USB-4716's 16 digital outputs (two ports of 8) behind TInstantDoCtrl_WriteBit, the function
# Advantech's Python wrapper binds (bdaqctrl.h: InstantDoCtrl_WriteBit(obj, port, bit, uint8 data)).
HEARTBEAT_LINE = 10  # port 1, bit 2


def _line(device, line=HEARTBEAT_LINE) -> int:
    return device.s.do_ports[line // 8] >> (line % 8) & 1


def test_the_heartbeat_line_toggles_once_per_successful_write_and_stops_when_the_device_goes(
        device, daqnavi_library):
    d = make_driver(config_for(daqnavi_library, heartbeat_do_channel=HEARTBEAT_LINE))
    d.open()
    levels = []
    for k in range(4):
        d.write_outputs_v([1.0 + k, 2.0])
        levels.append(_line(device))
    assert levels == [1, 0, 1, 0] and device.s.do_writes == 4
    assert device.s.do_ports[0] == 0 and device.s.do_ports[1] & ~0b100 == 0  # no other line moved
    device.fail(at_io=1, code=0xE0000023)  # the pumps' write fails: no edge for it
    with pytest.raises(DriverError, match="WriteAny failed: ErrorDeviceCommunicationFailed"):
        d.write_outputs_v([1.0, 1.0])
    assert device.s.do_writes == 4
    device.s.vanished = 1
    for _ in range(3):
        with pytest.raises(DriverError):
            d.write_outputs_v([0.0, 0.0])
    assert device.s.do_writes == 4 and _line(device) == 0  # the line holds still: the relay drops
    d.close()


def test_a_heartbeat_that_cannot_be_written_is_a_failed_write(device, daqnavi_library):
    d = make_driver(config_for(daqnavi_library, heartbeat_do_channel=HEARTBEAT_LINE))
    d.open()
    device.fail(at_io=2, code=0xE000001C)  # io 1 is the pumps' write, io 2 the heartbeat's
    with pytest.raises(DriverError, match=r"WriteBit of heartbeat line 10 failed: ErrorDeviceIoTimeOut"):
        d.write_outputs_v([1.0, 1.0])
    d.close()


def test_a_heartbeat_line_the_device_lacks_is_refused_at_open(device, daqnavi_library):
    d = make_driver(config_for(daqnavi_library, heartbeat_do_channel=16))
    with pytest.raises(DriverError, match="has 16 digital output lines, heartbeat_do_channel 16 does not exist"):
        d.open()
    with pytest.raises(ConfigError, match="heartbeat_do_channel"):
        config_for(daqnavi_library, heartbeat_do_channel=-1)


def test_closed_loop_with_the_heartbeat_gives_one_edge_per_cycle(device, daqnavi_library):
    config = config_for(daqnavi_library, heartbeat_do_channel=HEARTBEAT_LINE)
    driver = make_driver(config)
    driver.open()
    plant, records = run_closed_loop(config, driver, lambda v: device.serve([0, 1, 2, 3], v),
                                     lambda: tuple(device.s.ao_v[:2]), cycles=20)
    driver.close()
    assert all(r["fault"] is None for r in records)
    assert device.s.do_writes == 20
