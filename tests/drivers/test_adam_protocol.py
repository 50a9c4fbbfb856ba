"""The ADAM driver's exchanges, frame by frame, against a script of (sent frame, reply frame) pairs.

In the style of pymeasure's expected-protocol tests (pymeasure.test.expected_protocol): the pairs are
written here from the manual's command syntax, not taken from the driver, and the driver talks to them over
a real pseudo-terminal. Each reply is sent only if the frame received is the one expected.

Source: Advantech, ADAM 4000 Series Data Acquisition Modules User's Manual, editions [A] and [B] (see
drivers/adam_emulator.py). Frames, by page:
  $AAM -> !AA(name)                          4017+ p. 5-13, 4024 p. 6-21 ("!AA4024")
  $AA2 -> !AATTCCFF (CC 06 = 9600 baud, FF bits 1-0 = 00 engineering units, bit 6 checksum)   pp. 5-9, 6-20
  $AA8Ci -> !AACiRrr (07 = 4-20 mA)          p. 5-29 (example $028C5 -> !02C5R21), codes p. 4-16
  $AA8Cn -> !AACnxx (32 = -10..+10 V)        4024 p. 6-21, types p. 6-20
  $AAY -> !AAnnnn, $AAXnnnn -> !AA           [A] p. 6-21 (example $02Y -> !020030, p. 5-31)
  $AAX1 -> !AAnnnn, $AAX0nnnn -> !AA         [B] p. 6-21
  unknown command -> ?AA                     p. 5-28
  #AAECn(data) -> !AA, $AAECn -> !AA(data)   pp. 6-20, 6-21
  #AA -> >(data x 8)                         4017+ p. 4-16; #AACn(data) -> !AA   p. 6-20
  checksum: two hex digits just before the CR, the modulo-256 sum of the characters before it; a command
  whose checksum is missing or wrong gets no reply (Advantech ADAM-5000 manual, Appendix D "How to Use the
  Checksum Feature", p. D-2, example $07S1RH -> $07S1RHA9 on p. D-3:
  https://manualsdump.com/en/manuals/advantech-5000_series/165705/269)
"""

from __future__ import annotations

import os
import select
import threading
import time

import pytest

from drivers import DriverError, make_driver
from drivers.adam_emulator import PtyPort
from qtsd.config import parse_config

IDENTIFY_AND_CHECK_INPUTS = [
    ("$01M", "!014017P"),
    ("$012", "!01FF0600"),
    ("$018C0", "!01C0R07"),
    ("$018C1", "!01C1R07"),
    ("$018C2", "!01C2R07"),
    ("$018C3", "!01C3R07"),
    ("$02M", "!024024"),
    ("$022", "!02FF0600"),
    ("$028C0", "!02C032"),
    ("$028C1", "!02C132"),
]
EMERGENCY_STOP_DATA = [
    ("#02EC0+00.000", "!02"),
    ("$02EC0", "!02+00.000"),
    ("#02EC1+00.500", "!02"),
    ("$02EC1", "!02+00.500"),
]
# host_watchdog_s = 10.0: nnnn = 0100 tenths of a second
WATCHDOG_B = [("$02Y", "?02"), ("$02X1", "!020000"), ("$02X00100", "!02"), ("$02X1", "!020100")]
WATCHDOG_A = [("$02Y", "!020000"), ("$02X0100", "!02"), ("$02Y", "!020100")]
ONE_CYCLE = [
    ("#01", ">+04.000+12.000+20.000+08.000+00.000+00.000+00.000+00.000"),
    ("#02C0+02.500", "!02"),
    ("#02C1+01.250", "!02"),
]


def with_checksum(text: str) -> str:
    return text + f"{sum(text.encode('ascii')) % 256:02X}"


class ScriptedModules:
    """The far end of a pty that answers a script of (expected frame, reply) and records what it got."""

    def __init__(self, pairs, checksum: bool = False):
        self.pty = PtyPort()
        self.pairs = [(with_checksum(s) if checksum else s, with_checksum(r) if checksum and r else r)
                      for s, r in pairs]
        self.received: list[str] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self):
        pending = b""
        while not self._stop.is_set():
            ready, _, _ = select.select([self.pty.master_fd], [], [], 0.01)
            if not ready:
                continue
            try:
                pending += os.read(self.pty.master_fd, 4096)
            except OSError:
                return
            while b"\r" in pending:
                raw, pending = pending.split(b"\r", 1)
                got = raw.decode("ascii", "replace")
                k = len(self.received)
                self.received.append(got)
                if k < len(self.pairs) and self.pairs[k][0] == got and self.pairs[k][1] is not None:
                    os.write(self.pty.master_fd, self.pairs[k][1].encode("ascii") + b"\r")

    def expected_sent(self):
        return [s for s, _ in self.pairs]

    def close(self):
        self._stop.set()
        self._thread.join(2.0)
        self.pty.close()


def _driver(port, **driver):
    return make_driver(parse_config({"driver": {"kind": "adam", "port": port, "timeout_s": 0.25, "retries": 0,
                                                "safe_output_v": [0.0, 0.5], **driver}}))


@pytest.mark.parametrize("checksum", [False, True])
@pytest.mark.parametrize("dialect, watchdog", [("B: $AAX0nnnn/$AAX1", WATCHDOG_B), ("A: $AAXnnnn/$AAY", WATCHDOG_A)])
def test_open_and_one_cycle_frame_by_frame(dialect, watchdog, checksum):
    pairs = IDENTIFY_AND_CHECK_INPUTS + watchdog + EMERGENCY_STOP_DATA + ONE_CYCLE
    line = ScriptedModules(pairs, checksum)
    try:
        d = _driver(line.pty.slave_path, checksum=checksum)
        d.open()
        volts = d.read_channels_v()
        d.write_outputs_v([2.5, 1.25])
        d.close()
        assert line.received == line.expected_sent()
        assert volts == pytest.approx([0.88, 2.64, 4.40, 1.76])
    finally:
        line.close()


def test_the_checksums_of_the_script_are_the_manuals_byte_sum():
    assert with_checksum("$07S1RH") == "$07S1RHA9"  # Advantech's own example, p. D-3
    assert with_checksum("$01M") == "$01MD2"  # '$' 0x24 + '0' 0x30 + '1' 0x31 + 'M' 0x4D


def test_a_wrong_range_stops_the_open_at_that_channel_before_anything_is_written():
    pairs = IDENTIFY_AND_CHECK_INPUTS[:3] + [("$018C1", "!01C1R08")]
    line = ScriptedModules(pairs)
    try:
        d = _driver(line.pty.slave_path)
        with pytest.raises(DriverError, match=r"channel 1 is on range 08 \(\+-10 V\); qtsd needs range 07"):
            d.open()
        assert line.received == line.expected_sent()
    finally:
        line.close()


def test_after_a_failed_write_reopening_probes_the_input_module_only():
    pairs = (IDENTIFY_AND_CHECK_INPUTS + WATCHDOG_B + EMERGENCY_STOP_DATA
             + [("#02C0+02.500", None)]  # no reply: the write is not confirmed
             + [("$01M", "!014017P"), ("$012", "!01FF0600")])
    line = ScriptedModules(pairs)
    try:
        d = _driver(line.pty.slave_path)
        d.open()
        with pytest.raises(DriverError, match=r"no valid reply from module 02 to '#02C0\+02.500'"):
            d.write_outputs_v([2.5, 1.25])
        d.close()
        with pytest.raises(DriverError, match="ADAM-4024 at 02 did not confirm its outputs"):
            d.open()
        time.sleep(0.1)  # anything more the driver sent would have arrived by now
        assert line.received == line.expected_sent()
    finally:
        line.close()
