"""ADAM-4017+ (inputs) and ADAM-4024 (outputs) modules on RS-485, through pyserial.

The ADAM-4017+ measures the transmitters' 4-20 mA itself (its range 07);
this driver reports each as the voltage it would make across the configured
shunt (sensors.shunt_resistance_ohm), so the same conversion (qtsd.plant.signals)
serves every driver.

Every exchange is one command and one reply. A reply that times out, is
garbled or fails its checksum is retried ``retries`` times; stale bytes on
the line are discarded before each command and junk before a reply's first
character is skipped (resynchronisation).

Commands, from Advantech's "ADAM 4000 Series Data Acquisition Modules User's
Manual" (the editions [A] and [B] of drivers/adam_emulator.py; pages are the
same in both unless said):

    $AAM        module name                          4017+ p. 5-13; 4024 p. 6-21
    $AA2        !AATTCCFF: FF bits 1-0 data format   4017+ p. 5-9; 4024 p. 6-20
    $AA8Ci      !AACiRrr: range of input i (07 = 4-20 mA)         4017+ p. 5-29, codes p. 4-16
    $AA8Cn      !AACnxx: type of output n (32 = -10..+10 V)       4024 p. 6-21, codes p. 6-20
    $AAY / $AAX1          read the communication watchdog ([A] / [B], p. 6-21)
    $AAXnnnn / $AAX0nnnn  set it, nnnn x 0.1 s                ([A] / [B], p. 6-21)
    #AAECn(data), $AAECn  set / read back the emergency-stop data of output n (pp. 6-20, 6-21)
    #AA         >(8 x +dd.ddd) all inputs (+999999 / -000000: over / under range, p. 4-16)
    #AACn(data) set output n (p. 4-25, 6-20)

At open the driver reads and checks every setting it depends on (names,
engineering-unit data format, input ranges, output types), finds which of
the two watchdog dialects the ADAM-4024 speaks by reading it, sets it and
reads it back, and writes and reads back the emergency-stop data. The
manual does not say what the 4024 does when its watchdog expires: see the
docs/drivers/adam.md for what is documented and what is assumed.

While the outputs are unconfirmed (an exchange with the ADAM-4024 failed),
a reopen does not address the 4024 until host_watchdog_s plus a margin has
passed since: every frame it receives would restart its watchdog and keep
the last output alive. Only the input module is probed meanwhile.
"""

from __future__ import annotations

import math
import re
import termios
import time
from typing import Annotated, Literal, Sequence

import serial
from pydantic import Field, model_validator

from qtsd.section import Volts

from .adam_protocol import format_value, frame, parse_readings, parse_values, unframe
from .base import Driver, DriverError
from .hardware import HardwareDriverSection


class AdamDriverSection(HardwareDriverSection):
    """ADAM-4017+ (inputs, 4-20 mA range) and ADAM-4024 (outputs) on RS-485, ASCII protocol."""

    kind: Literal["adam"]
    port: Annotated[str, Field(min_length=1)] = "/dev/ttyUSB0"
    baudrate: Literal[1200, 2400, 4800, 9600, 19200, 38400, 57600, 115200] = 9600
    input_address: Annotated[int, Field(ge=0, le=255)] = 1  # ADAM-4017+
    output_address: Annotated[int, Field(ge=0, le=255)] = 2  # ADAM-4024
    input_channels: Annotated[list[Annotated[int, Field(ge=0, le=7)]], Field(min_length=4, max_length=4)] = [0, 1, 2, 3]
    output_channels: Annotated[list[Annotated[int, Field(ge=0, le=3)]], Field(min_length=2, max_length=2)] = [0, 1]
    checksum: bool = False
    timeout_s: Annotated[float, Field(gt=0, le=5)] = 0.1
    retries: Annotated[int, Field(ge=0, le=10)] = 2
    # The ADAM-4024's communication watchdog period and emergency-stop data (docs/drivers/adam.md: what the manual
    # documents of them, and what is assumed).
    host_watchdog_s: Annotated[float, Field(ge=0.1, le=999.9)] = 10.0
    # Within the pumps' output range (checked across sections); the ADAM-4024 spans +-10 V.
    safe_output_v: Annotated[list[Volts], Field(min_length=2, max_length=2)] = [0.0, 0.0]

    @model_validator(mode="after")
    def _distinct_modules(self):
        if self.input_address == self.output_address:
            raise ValueError(f"input_address and output_address must differ (both {self.input_address})")
        return self

    def check_with(self, config) -> None:
        pumps = config.pumps
        for j, v in enumerate(self.safe_output_v):
            if not pumps.output_min_v <= v <= pumps.output_max_v:
                raise ValueError(
                    f"driver.safe_output_v[{j}] ({v}) must lie within the pumps' output range "
                    f"[{pumps.output_min_v}, {pumps.output_max_v}] V"
                )


INPUT_RANGE = "07"  # 4-20 mA (p. 4-16)
INPUT_RANGES = {"07": "4-20 mA", "08": "+-10 V", "09": "+-5 V", "0A": "+-1 V", "0B": "+-500 mV", "0C": "+-150 mV",
                "0D": "+-20 mA"}
OUTPUT_TYPE = "32"  # -10 V to +10 V (p. 6-20)
OUTPUT_TYPES = {"30": "0-20 mA", "31": "4-20 mA", "32": "-10 V to +10 V"}
# (name, read, set) of the ADAM-4024's communication watchdog in the two editions (p. 6-21); Y first: a
# module of the other dialect refuses it as an unknown command (?AA), where $AAX1 is a malformed set to [A].
WATCHDOG_DIALECTS = (("XY", "Y", "X{:04d}"), ("X0X1", "X1", "X0{:04d}"))
# Not addressing the 4024 for host_watchdog_s after a failed exchange is what lets its watchdog act; the
# margin covers its 0.1 s resolution and our own timing.
HOLD_OFF_MARGIN_S = 1.0


def _name(body: str) -> str:
    return body[3:]


ADAM_4017_STEP_A = 1e-6  # +dd.ddd mA: the 4017+'s input step (ADAM-4000/5000 manuals, appendix B.1)


class AdamDriver(Driver):
    """ADAM-4017+ inputs and ADAM-4024 outputs on one RS-485 line, in the modules' ASCII protocol."""

    name = "adam"

    def __init__(self, section, shunt_resistance_ohm: float):
        self.cfg = section
        self._shunt_ohm = shunt_resistance_ohm
        self._port: serial.Serial | None = None
        self._in = f"{section.input_address:02X}"
        self._out = f"{section.output_address:02X}"
        self.retried = 0  # replies that had to be asked again (garbled, timed out), for the log
        self.watchdog_dialect: str | None = None  # found at open: "XY" ([A]) or "X0X1" ([B])
        self.outputs_confirmed = False  # the last write of the outputs was answered by the ADAM-4024
        self._out_failed_at: float | None = None  # monotonic time of the last failed exchange with the 4024

    def _fail(self, what: str) -> DriverError:
        return DriverError(f"adam: {self.cfg.port}: {what}")

    # -- one exchange -----------------------------------------------------

    def _exchange(self, command: str, expect: str, parse=None, probe: bool = False):
        """Send ``command``; return the first valid reply starting with ``expect`` (``parse``d if given).

        ``parse(body)`` returns None for a reply that is well framed but not
        well formed; that counts as garbled and is asked again. With
        ``probe``, a refusal (?AA) or no valid reply returns None instead of
        raising.
        """
        if self._port is None:
            raise self._fail(f"cannot send {command}: the port is not open")
        try:
            return self._ask(command, expect, parse, probe)
        except DriverError as e:
            # The 4024 heard a frame it did not (validly) answer. A line that failed (unplugged) delivered
            # nothing, so it fed no watchdog.
            if command[1:3] == self._out and not getattr(e, "line_failed", False):
                self._out_failed_at = time.monotonic()
            raise

    def _ask(self, command: str, expect: str, parse, probe: bool):
        wire = frame(command, self.cfg.checksum)
        last = "no reply"
        refusal = "?" + command[1:3]
        for attempt in range(self.cfg.retries + 1):
            if attempt:
                self.retried += 1
            try:
                self._port.reset_input_buffer()  # a late reply to an earlier try is not this one's
                self._port.write(wire)
                # Each read waits up to timeout_s (set once at open: changing it reconfigures the tty);
                # frames of noise are skipped until the deadline.
                deadline = time.monotonic() + self.cfg.timeout_s
                while time.monotonic() < deadline:
                    raw = self._port.read_until(b"\r")
                    if not raw.endswith(b"\r"):
                        last = "timeout" if not raw else f"incomplete reply {raw!r}"
                        break
                    body = self._resync(raw)
                    if body is None:
                        last = f"garbled reply {raw!r}"
                        continue
                    if body == refusal:
                        if probe:
                            return None
                        raise self._fail(f"module {command[1:3]} refused {command!r} (replied {body!r})")
                    if not body.startswith(expect):
                        last = f"unexpected reply {body!r}"
                        continue
                    if parse is None:
                        return body
                    parsed = parse(body)
                    if parsed is not None:
                        return parsed
                    last = f"malformed reply {body!r}"
            except (serial.SerialException, OSError, termios.error) as e:  # termios.error: the line went away
                error = self._fail(f"serial I/O failed: {e}")
                error.line_failed = True
                raise error from None
        if probe:
            if command[1:3] == self._out:
                self._out_failed_at = time.monotonic()
            return None
        raise self._fail(f"no valid reply from module {command[1:3]} to {command!r} after "
                         f"{self.cfg.retries + 1} tries (last: {last})")

    def _resync(self, raw: bytes) -> str | None:
        """The reply in ``raw``, skipping any line noise before its first character (> ! ?)."""
        for start in range(len(raw)):
            if raw[start:start + 1] in (b">", b"!", b"?"):
                body = unframe(raw[start:], self.cfg.checksum)
                if body is not None:
                    return body
        return None

    # -- the checks at open -------------------------------------------------

    def _check_module(self, address: str, model: str, label: str) -> None:
        name = _name(self._exchange(f"${address}M", f"!{address}"))
        if not name.startswith(model):
            raise self._fail(f"module at address {address} is an ADAM-{name}, expected an {label}")
        # $AA2 -> !AATTCCFF; FF bits 1-0 are the data format, 00 = engineering units (+dd.ddd), the only
        # one this driver reads and writes (Figure 4-1, p. 5-9).
        status = self._exchange(f"${address}2", f"!{address}",
                                lambda b: b[3:] if re.fullmatch(r"[0-9A-F]{6}", b[3:]) else None)
        data_format = int(status[4:6], 16) & 0x03
        if data_format != 0:
            raise self._fail(f"{label} at {address} sends data format {data_format:02b} ($AA2 -> {status}); "
                             f"qtsd needs engineering units (00)")

    def _check_input_ranges(self) -> None:
        a = self._in
        for ch in sorted(set(self.cfg.input_channels)):
            code = self._exchange(f"${a}8C{ch}", f"!{a}C{ch}R",
                                  lambda b: b[-2:] if re.fullmatch(r"[0-9A-F]{2}", b[len(a) + 4:]) else None)
            if code != INPUT_RANGE:
                raise self._fail(f"ADAM-4017+ at {a} channel {ch} is on range {code} "
                                 f"({INPUT_RANGES.get(code, 'unknown')}); qtsd needs range {INPUT_RANGE} "
                                 f"({INPUT_RANGES[INPUT_RANGE]}): set it with ${a}7C{ch}R{INPUT_RANGE}")

    def _check_output_types(self) -> None:
        a = self._out
        for ch in sorted(set(self.cfg.output_channels)):
            code = self._exchange(f"${a}8C{ch}", f"!{a}C{ch}",
                                  lambda b: b[-2:] if re.fullmatch(r"\d\d", b[len(a) + 3:]) else None)
            if code != OUTPUT_TYPE:
                raise self._fail(f"ADAM-4024 at {a} output {ch} is type {code} "
                                 f"({OUTPUT_TYPES.get(code, 'unknown')}); qtsd needs type {OUTPUT_TYPE} "
                                 f"({OUTPUT_TYPES[OUTPUT_TYPE]}): set it with ${a}7C{ch}R{OUTPUT_TYPE}")

    def _arm_watchdog(self) -> None:
        a = self._out
        tenths = round(self.cfg.host_watchdog_s * 10)
        four_digits = lambda b: int(b[3:]) if re.fullmatch(r"\d{4}", b[3:]) else None  # noqa: E731
        for dialect, read, write in WATCHDOG_DIALECTS:
            if self._exchange(f"${a}{read}", f"!{a}", four_digits, probe=True) is None:
                continue
            self._exchange(f"${a}{write.format(tenths)}", f"!{a}")
            back = self._exchange(f"${a}{read}", f"!{a}", four_digits)
            if back != tenths:
                raise self._fail(f"ADAM-4024 at {a}: its watchdog reads back {back / 10:g} s "
                                 f"(${a}{read}), {self.cfg.host_watchdog_s:g} s was set")
            self.watchdog_dialect = dialect
            return
        raise self._fail(f"ADAM-4024 at {a} answers neither ${a}Y nor ${a}X1: cannot arm its communication watchdog")

    def _store_emergency_values(self) -> None:
        a = self._out
        for ch, v in zip(self.cfg.output_channels, self.cfg.safe_output_v):
            self._exchange(f"#{a}EC{ch}{format_value(v)}", f"!{a}")
            back = self._exchange(f"${a}EC{ch}", f"!{a}", lambda b: parse_values(b[3:], 1))[0]
            if format_value(back) != format_value(v):
                raise self._fail(f"ADAM-4024 at {a} output {ch}: emergency-stop data reads back {back:g} V "
                                 f"(${a}EC{ch}), {format_value(v)} was written")

    # -- Driver interface -------------------------------------------------

    def _hold_off_left_s(self) -> float:
        if self._out_failed_at is None:
            return 0.0
        return self._out_failed_at + self.cfg.host_watchdog_s + HOLD_OFF_MARGIN_S - time.monotonic()

    def open(self) -> None:
        self.close()
        try:
            self._port = serial.Serial(self.cfg.port, self.cfg.baudrate, bytesize=8, parity="N", stopbits=1,
                                       timeout=self.cfg.timeout_s, write_timeout=1.0)
        except (serial.SerialException, OSError, ValueError, termios.error) as e:
            self._port = None
            raise self._fail(f"cannot open the serial port: {e}") from None
        try:
            left = self._hold_off_left_s()
            self._check_module(self._in, "4017", "ADAM-4017+")
            if left > 0:
                raise self._fail(f"the ADAM-4024 at {self._out} did not confirm its outputs; not addressing it "
                                 f"for another {left:.1f} s so that its own watchdog "
                                 f"({self.cfg.host_watchdog_s:g} s) can act")
            self._check_input_ranges()
            self._check_module(self._out, "4024", "ADAM-4024")
            self._check_output_types()
            self._arm_watchdog()
            self._store_emergency_values()
        except DriverError:
            self.close()
            raise

    @property
    def input_resolution_v(self) -> float:
        """The ADAM-4017+'s last digit across the shunt: it reports mA as +dd.ddd, so 1 uA at +-20 mA
        (ADAM-4000/5000 manuals, appendix B.1, analog input data formats), times the configured shunt."""
        return ADAM_4017_STEP_A * self._shunt_ohm

    def read_channels_v(self) -> tuple[float, float, float, float]:
        values = self._exchange(f"#{self._in}", ">", lambda body: parse_readings(body[1:], 8))
        ma = [values[ch] for ch in self.cfg.input_channels]  # +-inf (over / under range) stays non-finite
        v = [i * 1e-3 * self._shunt_ohm for i in ma]
        return (v[0], v[1], v[2], v[3])

    def write_outputs_v(self, volts: Sequence[float]) -> None:
        if len(volts) != 2:
            raise ValueError(f"adam: expected 2 output voltages, got {len(volts)}")
        values = [float(v) for v in volts]
        if not all(math.isfinite(v) for v in values):
            raise self._fail(f"refused to write non-finite output voltages {values}")
        self.outputs_confirmed = False
        for ch, v in zip(self.cfg.output_channels, values):
            v = min(max(v, 0.0), 10.0)  # type 32 spans -10..+10 V; a pump takes no negative drive
            self._exchange(f"#{self._out}C{ch}{format_value(v)}", f"!{self._out}")
        self.outputs_confirmed = True
        self._out_failed_at = None

    def close(self) -> None:
        if self._port is not None:
            port, self._port = self._port, None
            try:
                port.close()
            except (serial.SerialException, OSError, termios.error):
                pass


def build(config, scenario=None, clock=None) -> AdamDriver:
    """The registry's factory (drivers.make_driver): the driver of ``config.driver``, not opened."""
    return AdamDriver(config.driver, config.sensors.shunt_resistance_ohm)
