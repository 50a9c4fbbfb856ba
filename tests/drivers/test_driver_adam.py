"""drivers.adam over a real pseudo-terminal against drivers.adam_emulator (ADAM-4017+ and ADAM-4024).

Expected volts: the 4017+ reports mA; the driver gives I x 220 ohm, so
4, 12, 20 and 8 mA are 0.88, 2.64, 4.40 and 1.76 V. The emulator formats
+dd.ddd, so a reading is exact to 0.5 uA (0.11 mV across 220 ohm).
Manual pages (Advantech ADAM 4000 Series User's Manual, editions [A] and [B]
as named in drivers/adam_emulator.py): range codes 07 4-20 mA / 08 +-10 V
p. 4-16; $AA8Ci p. 5-29; 4024 output types 30/31/32 p. 6-20; watchdog
$AAXnnnn/$AAY [A] and $AAX0nnnn/$AAX1 [B] p. 6-21; over range +999999 p. 4-16.
"""

import math
import os
import time

import pytest

from helpers.rigs import AdamBench, point_link
from drivers import DriverError, make_driver
from drivers.adam_protocol import checksum, frame, unframe
from qtsd.config import parse_config

R = 220.0


@pytest.fixture
def rig():
    r = AdamBench()
    yield r
    r.unplug()


def config_for(port, **driver):
    # 0.25 s is far longer than a pty round trip, so that a busy shared machine causes no spurious retries.
    return parse_config({"driver": {"kind": "adam", "port": str(port), "timeout_s": 0.25, "retries": 2, **driver}})


@pytest.fixture
def driver(rig):
    d = make_driver(config_for(rig.pty.slave_path))
    d.open()
    yield d
    d.close()


def test_protocol_checksum_is_the_byte_sum_modulo_256():
    # '#' 0x23 + '0' 0x30 + '1' 0x31 = 0x84
    assert checksum("#01") == "84"
    assert frame("#01", True) == b"#0184\r"
    assert unframe(b"#0184\r", True) == "#01"
    assert unframe(b"#0185\r", True) is None


def test_reads_the_four_transmitters_as_shunt_volts(driver, rig):
    assert driver.read_channels_v() == pytest.approx([0.88, 2.64, 4.40, 1.76], abs=1e-9)
    rig.currents_ma[1] = 0.0  # an open loop reads 0 mA: 0 V, which NE43 calls failed
    assert driver.read_channels_v()[1] == 0.0


@pytest.mark.parametrize("dialect", ["X0X1", "XY"])
def test_open_finds_the_watchdog_dialect_arms_it_and_stores_the_emergency_stop_data(dialect):
    rig = AdamBench(dialect=dialect)
    try:
        d = make_driver(config_for(rig.pty.slave_path, host_watchdog_s=12.5, safe_output_v=[0.4, 0.6]))
        d.open()
        assert d.watchdog_dialect == dialect
        assert rig.ao.watchdog_s == pytest.approx(12.5)
        assert rig.ao.emergency_v[:2] == [0.4, 0.6]
        d.close()
    finally:
        rig.unplug()


def test_an_input_channel_on_the_10_v_range_is_refused_with_one_line_naming_it(rig):
    rig.ai.ranges[2] = "08"  # +-10 V: it would answer +dd.ddd in volts, read as mA with no error
    d = make_driver(config_for(rig.pty.slave_path))
    with pytest.raises(DriverError) as e:
        d.open()
    message = str(e.value)
    assert "\n" not in message
    assert "ADAM-4017+ at 01 channel 2 is on range 08 (+-10 V); qtsd needs range 07 (4-20 mA)" in message
    assert rig.ao.watchdog_s == 0.0  # refused before anything was written to the outputs


def test_an_unused_input_channel_on_another_range_is_accepted(rig):
    rig.ai.ranges[6] = "08"
    d = make_driver(config_for(rig.pty.slave_path))
    d.open()
    d.close()


def test_an_output_of_a_current_type_is_refused_with_one_line_naming_it(rig):
    rig.ao.output_types[1] = "30"  # 0-20 mA
    d = make_driver(config_for(rig.pty.slave_path))
    with pytest.raises(DriverError, match=r"ADAM-4024 at 02 output 1 is type 30 \(0-20 mA\); qtsd needs type 32 "
                                          r"\(-10 V to \+10 V\)"):
        d.open()


def test_a_module_not_in_engineering_units_is_refused(rig):
    rig.ai.data_format = 2  # hexadecimal
    d = make_driver(config_for(rig.pty.slave_path))
    with pytest.raises(DriverError, match=r"ADAM-4017\+ at 01 sends data format 10 .*engineering units"):
        d.open()


def test_a_4024_that_knows_neither_watchdog_command_is_refused(rig):
    rig.ao.commands = [c for c in rig.ao.commands if not c[0].startswith(r"\$X") and c[0] != r"\$Y"]
    d = make_driver(config_for(rig.pty.slave_path))
    with pytest.raises(DriverError, match=r"ADAM-4024 at 02 answers neither \$02Y nor \$02X1"):
        d.open()


def test_emergency_stop_data_that_does_not_read_back_is_refused(rig):
    rig.ao.commands = [(p, (lambda self, aa, now, ch, data: f"!{aa}") if p.startswith("#EC") else h)
                       for p, h in rig.ao.commands]  # acknowledges, stores nothing
    d = make_driver(config_for(rig.pty.slave_path, safe_output_v=[0.4, 0.0]))
    with pytest.raises(DriverError, match=r"output 0: emergency-stop data reads back 0 V \(\$02EC0\), \+00.400"):
        d.open()


@pytest.mark.parametrize("form, expected", [("marker", math.inf), ("value", 99.999e-3 * R)])
def test_over_range_readings_reach_the_caller_as_they_are(driver, rig, form, expected):
    rig.ai.over_range = form  # "+999999" is the manual's over-range reading; +99.999 a hostile bus's
    assert driver.read_channels_v() == pytest.approx([expected] * 4)


def test_writes_the_pump_outputs_and_clamps_to_the_pumps_range(driver, rig):
    driver.write_outputs_v([2.5, 1.25])
    assert rig.ao.outputs_v == [2.5, 1.25, 0.0, 0.0]
    driver.write_outputs_v([12.0, -1.0])
    assert rig.ao.outputs_v[:2] == [10.0, 0.0]


def test_output_channels_map_to_the_configured_module_outputs(rig):
    d = make_driver(config_for(rig.pty.slave_path, output_channels=[3, 1]))
    d.open()
    d.write_outputs_v([2.0, 3.0])
    assert rig.ao.outputs_v == [0.0, 3.0, 0.0, 2.0]
    d.close()


def test_with_checksums_on_both_ends(rig):
    rig.bus.checksum = True
    d = make_driver(config_for(rig.pty.slave_path, checksum=True))
    d.open()
    assert d.read_channels_v() == pytest.approx([0.88, 2.64, 4.40, 1.76], abs=1e-9)
    d.close()


def test_a_checksum_mismatch_gets_silence_and_a_clear_error(rig):
    rig.bus.checksum = True  # the modules expect checksums, the driver sends none
    d = make_driver(config_for(rig.pty.slave_path))
    with pytest.raises(DriverError, match=r"^adam: .*no valid reply from module 01 to '\$01M' after 3 tries \(last: timeout\)"):
        d.open()
    assert rig.bus.silent == 3 and rig.bus.frames == 3


@pytest.mark.slow
def test_garbled_replies_are_asked_again(driver, rig):
    rig.bus.garble_replies = 2
    assert driver.read_channels_v() == pytest.approx([0.88, 2.64, 4.40, 1.76], abs=1e-9)
    assert driver.retried == 2
    rig.bus.garble_replies = 3
    with pytest.raises(DriverError, match=r"after 3 tries \(last: (garbled|malformed|timeout)"):
        driver.read_channels_v()


def test_resynchronises_after_a_line_of_noise_before_the_reply(driver, rig):
    rig.bus.noise_before_replies = 1
    os.write(rig.pty.master_fd, b"\x13junk\r\x00")  # stale bytes on the line before the command
    assert driver.read_channels_v() == pytest.approx([0.88, 2.64, 4.40, 1.76], abs=1e-9)
    assert driver.retried == 0  # skipped within the same exchange, not asked again


@pytest.mark.slow
def test_timeouts_are_retried_then_reported(driver, rig):
    rig.bus.drop_replies = 2
    driver.write_outputs_v([1.0, 1.0])
    assert driver.retried == 2 and rig.ao.outputs_v[:2] == [1.0, 1.0]
    rig.bus.drop_replies = 3
    with pytest.raises(DriverError, match=r"no valid reply from module 01 to '#01' after 3 tries \(last: timeout\)"):
        driver.read_channels_v()


def test_a_wrong_module_at_the_input_address_is_named(rig):
    d = make_driver(config_for(rig.pty.slave_path, input_address=2, output_address=1))
    with pytest.raises(DriverError, match="module at address 02 is an ADAM-4024, expected an ADAM-4017"):
        d.open()


def test_missing_port_is_one_clear_error(tmp_path):
    d = make_driver(config_for(tmp_path / "ttyUSB9"))
    with pytest.raises(DriverError, match=r"^adam: .*ttyUSB9: cannot open the serial port: .*No such file"):
        d.open()


@pytest.mark.slow
def test_the_emulated_watchdog_puts_the_pumps_at_their_emergency_data_when_the_host_goes_silent(rig):
    # What the 4024 does on expiry is not in the manual: this is the emulator's assumption (docs/drivers/adam.md).
    d = make_driver(config_for(rig.pty.slave_path, host_watchdog_s=1.0, safe_output_v=[0.2, 0.3]))
    d.open()
    d.write_outputs_v([2.5, 2.0])
    time.sleep(0.3)
    assert rig.ao.outputs_v[:2] == [2.5, 2.0]  # 0.3 s of silence is within the 1 s watchdog
    time.sleep(1.2)
    assert rig.ao.watchdog_tripped and rig.ao.outputs_v[:2] == [0.2, 0.3]
    d.write_outputs_v([2.5, 2.0])  # the host is back
    assert not rig.ao.watchdog_tripped and rig.ao.outputs_v[:2] == [2.5, 2.0]
    d.close()


def _frames_to(bus, address: str, since_s: float) -> list[str]:
    return [body for t, body in bus.received if t > since_s and body[1:3] == address]


@pytest.mark.slow
def test_while_the_outputs_are_unconfirmed_reopening_leaves_the_4024_alone_so_that_its_watchdog_acts(rig):
    # Issue 10.5: with replies later than timeout_s the reconnect probes ($02M) kept feeding the 4024's
    # watchdog, and it held the last output. Here only the 4024 is late, so reopening reaches it unless
    # the driver holds off; the daemon reopens every 0.1 s.
    watchdog_s = 0.5
    d = make_driver(config_for(rig.pty.slave_path, host_watchdog_s=watchdog_s, safe_output_v=[0.2, 0.3],
                               timeout_s=0.1, retries=1))
    d.open()
    d.write_outputs_v([2.49, 2.0])
    assert d.outputs_confirmed
    rig.ao.reply_delay_s = 0.5  # later than timeout_s x (retries + 1)
    with pytest.raises(DriverError, match="no valid reply from module 02"):
        d.write_outputs_v([2.49, 2.0])
    failed = time.monotonic()
    assert not d.outputs_confirmed
    d.close()
    tripped_at = None
    while time.monotonic() - failed < watchdog_s + 1.0:
        with pytest.raises(DriverError, match=r"ADAM-4024 at 02 did not confirm its outputs; not addressing it"):
            d.open()
        if tripped_at is None and rig.ao.watchdog_tripped:
            tripped_at = time.monotonic()
        time.sleep(0.1)
    assert _frames_to(rig.bus, "02", failed) == []  # the input module was probed, the 4024 left alone
    assert _frames_to(rig.bus, "01", failed)
    assert tripped_at is not None and tripped_at - failed < watchdog_s + 0.3
    assert rig.ao.outputs_v[:2] == [0.2, 0.3]  # the emulated 4024's (assumed) action on expiry
    time.sleep(0.6)  # the hold-off is host_watchdog_s + 1 s: past it, the 4024 is addressed again
    rig.ao.reply_delay_s = None
    d.open()
    d.write_outputs_v([1.0, 1.0])
    assert d.outputs_confirmed and rig.ao.outputs_v[:2] == [1.0, 1.0]
    d.close()


@pytest.mark.slow
def test_a_failed_safe_write_restarts_the_hold_off(rig):
    d = make_driver(config_for(rig.pty.slave_path, host_watchdog_s=0.2, timeout_s=0.1, retries=0))
    d.open()
    rig.ao.reply_delay_s = 0.5
    with pytest.raises(DriverError):
        d.write_outputs_v([1.0, 1.0])
    time.sleep(0.8)  # < 0.2 s + 1 s since the failure
    with pytest.raises(DriverError, match="not addressing it for another 0.[1-5] s"):
        d.open()


def test_an_unplugged_line_does_not_hold_off_the_4024_after_it_is_plugged_back(tmp_path):
    # Frames that never left the host fed no watchdog: reconnecting at once is safe.
    link = tmp_path / "ttyQTSD"
    first = AdamBench()
    os.symlink(first.pty.slave_path, link)
    d = make_driver(config_for(link, host_watchdog_s=5.0))
    d.open()
    first.unplug()
    with pytest.raises(DriverError, match="serial I/O failed"):
        d.write_outputs_v([1.0, 1.0])
    d.close()
    second = AdamBench()
    point_link(link, second.pty.slave_path)
    try:
        d.open()
        d.write_outputs_v([1.0, 1.0])
        assert d.outputs_confirmed
        d.close()
    finally:
        second.unplug()
