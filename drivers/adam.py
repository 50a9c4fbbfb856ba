"""ADAM-4017+ (inputs) and ADAM-4024 (outputs) modules on RS-485, through pyserial.

The ADAM-4017+ measures the transmitters' 4-20 mA itself (its current
range, internal shunt); this driver reports each as the voltage it would
make across the configured shunt (sensors.shunt_resistance_ohm), so the
same conversion (qtsd.signals) serves every driver.

Every exchange is one command and one reply. A reply that times out, is
garbled or fails its checksum is retried ``retries`` times; stale bytes on
the line are discarded before each command and junk before a reply's first
character is skipped (resynchronisation). At open the driver checks that
both modules answer with their names, stores the safe output values in the
ADAM-4024 and arms its host watchdog: if qtsd stops talking, the module
puts the pumps at their safe values by itself.
"""

from __future__ import annotations

import math
import termios
import time
from typing import Sequence

import serial

from .adam_protocol import format_value, frame, parse_values, unframe
from .base import Driver, DriverError


class AdamDriver(Driver):
    name = "adam"

    def __init__(self, section, shunt_resistance_ohm: float):
        self.cfg = section
        self._shunt_ohm = shunt_resistance_ohm
        self._port: serial.Serial | None = None
        self._in = f"{section.input_address:02X}"
        self._out = f"{section.output_address:02X}"
        self.retried = 0  # replies that had to be asked again (garbled, timed out), for the log

    def _fail(self, what: str) -> DriverError:
        return DriverError(f"adam: {self.cfg.port}: {what}")

    # -- one exchange -----------------------------------------------------

    def _exchange(self, command: str, expect: str, parse=None):
        """Send ``command``; return the first valid reply starting with ``expect`` (``parse``d if given).

        ``parse(body)`` returns None for a reply that is well framed but not
        well formed; that counts as garbled and is asked again.
        """
        if self._port is None:
            raise self._fail(f"cannot send {command}: the port is not open")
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
                raise self._fail(f"serial I/O failed: {e}") from None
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

    # -- Driver interface -------------------------------------------------

    def open(self) -> None:
        self.close()
        try:
            self._port = serial.Serial(self.cfg.port, self.cfg.baudrate, bytesize=8, parity="N", stopbits=1,
                                       timeout=self.cfg.timeout_s, write_timeout=1.0)
        except (serial.SerialException, OSError, ValueError, termios.error) as e:
            self._port = None
            raise self._fail(f"cannot open the serial port: {e}") from None
        try:
            for address, model in ((self._in, "4017"), (self._out, "4024")):
                name = self._exchange(f"${address}M", f"!{address}")[3:]
                if not name.startswith(model):
                    raise self._fail(f"module at address {address} is an ADAM-{name}, expected an ADAM-{model}")
            for ch, v in zip(self.cfg.output_channels, self.cfg.safe_output_v):
                self._exchange(f"#{self._out}EC{ch}{format_value(v)}", f"!{self._out}")
            self._exchange(f"${self._out}X0{round(self.cfg.host_watchdog_s * 10):04d}", f"!{self._out}")
        except DriverError:
            self.close()
            raise

    def read_channels_v(self) -> tuple[float, float, float, float]:
        values = self._exchange(f"#{self._in}", ">", lambda body: parse_values(body[1:], 8))
        ma = [values[ch] for ch in self.cfg.input_channels]
        v = [i * 1e-3 * self._shunt_ohm for i in ma]
        return (v[0], v[1], v[2], v[3])

    def write_outputs_v(self, volts: Sequence[float]) -> None:
        if len(volts) != 2:
            raise ValueError(f"adam: expected 2 output voltages, got {len(volts)}")
        values = [float(v) for v in volts]
        if not all(math.isfinite(v) for v in values):
            raise self._fail(f"refused to write non-finite output voltages {values}")
        for ch, v in zip(self.cfg.output_channels, values):
            v = min(max(v, 0.0), 10.0)  # the ADAM-4024's 0-10 V range
            self._exchange(f"#{self._out}C{ch}{format_value(v)}", f"!{self._out}")

    def close(self) -> None:
        if self._port is not None:
            port, self._port = self._port, None
            try:
                port.close()
            except (serial.SerialException, OSError, termios.error):
                pass
