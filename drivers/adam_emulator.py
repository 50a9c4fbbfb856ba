"""An emulator of an ADAM-4017+ (analog inputs) and an ADAM-4024 (analog outputs), from the manual's tables.

Source of every command below: Advantech, "ADAM 4000 Series Data Acquisition
Modules User's Manual". Two editions are cited; they differ in the 4024's
watchdog commands:

  [A] the edition at https://manualsdump.com/en/manuals/advantech-adam_4000/165703/
      (ADAM-4024 Command Review, p. 6-21: ``$AAXnnnn`` sets, ``$AAY`` reads);
  [B] the edition at http://38.142.81.21:8001/manual/advantech/adam-4050/user-manual-english/
      (the same table, p. 6-21: ``$AAX0nnnn`` sets, ``$AAX1`` reads).

Pages in both: ADAM-4024 Command Table p. 4-25, Command Review pp. 6-20/6-21
(output types xx = 30 0-20 mA, 31 4-20 mA, 32 -10..+10 V); 4017+ commands
pp. 5-9 ($AA2), 5-28 ($AA7CiRrr), 5-29 ($AA8Ci); the 4017+ command set table
p. 4-16 of the edition at https://www.easymanua.ls/advantech/adam-4000-series/manual?p=100
(range codes 07 = 4-20 mA, 08 = +-10 V, 09 = +-5 V, 0A = +-1 V, 0B = +-500 mV,
0C = +-150 mV, 0D = +-20 mA; an over-range channel reads ``+999999``, an
under-range one ``-000000``).

    ADAM-4017+   #AA        -> >(8 x data)           read all channels
                 #AAn       -> >(data)               read channel n
                 $AA2       -> !AATTCCFF             configuration (type, baud, format/checksum)
                 $AA7CiRrr  -> !AA                   set the range of channel i
                 $AA8Ci     -> !AACiRrr              read the range of channel i
                 $AAM       -> !AA4017P              module name
    ADAM-4024    #AACn(data)-> !AA                   set output n
                 #AASCn(data), #AAECn(data) -> !AA   set the start-up / emergency-stop data of n
                 $AA2       -> !AATTCCFF
                 $AA6Cn     -> !AA(data)             last value of output n
                 $AA7CnRxx  -> !AA                   set the output type of n
                 $AA8Cn     -> !AACnxx               read the output type of n (p. 6-21)
                 $AAACnZ    -> !AA                   EMS flag of n on (Z=1) / off (Z=0)
                 $AABCn     -> !AACnZ                read the EMS flag
                 $AADCn, $AAECn -> !AA(data)         read back the start-up / emergency-stop data
                 $AAM       -> !AA4024
                 watchdog   dialect "X0X1" [B]: $AAX0nnnn -> !AA, $AAX1 -> !AAnnnn
                            dialect "XY"   [A]: $AAXnnnn  -> !AA, $AAY  -> !AAnnnn   (nnnn x 0.1 s, 0 = off)

Where the manual disagrees with itself: the Command Table (p. 4-25) calls
$AA8Cn "Current Readback", the Command Review (p. 6-21) "Read Back CHn Output
Range -> !AACnxx"; the emulator follows the review, and the driver refuses a
reply of another form. The review's response column for #AAECn(data) reads
"!AAECn (data)" in the copies found; the emulator answers !AA, and the driver
accepts any reply that starts with !AA to it.

A command the module does not know gets ?AA (p. 5-28: "?AA(cr) if an invalid
operation was entered"). A frame that is not ASCII, has a wrong checksum, or
names no module on the bus gets no reply at all, as on the real bus.

What the manual documents of the 4024's safety functions: the emergency-stop
data of a channel applies when that channel's EMS flag is on and its
emergency digital input is active (``emergency_inputs``). What it does not
say: what the module does when the communication watchdog expires.
``watchdog_action`` models it: "emergency_data" (the assumption: the outputs
go to their emergency-stop data) or "hold" (nothing happens).

For tests and the HIL plant: ``garble_replies`` corrupts the next replies,
``drop_replies`` swallows them, ``noise_before_replies`` puts a line of noise
before them, ``reply_delay_s`` (of the bus, or of one module) sends every
reply that late (a slow or overloaded bus), and ``Adam4017.over_range`` presents every channel as over
range: "value" reads +99.999 (as a hostile bus would), "marker" the manual's
``+999999``.
"""

from __future__ import annotations

import os
import re
import select
import threading
import time
from typing import Callable, Sequence

from .adam_protocol import format_value, frame, parse_values, unframe

MAX_FRAME = 64  # longer runs without CR are line noise, dropped
BAUD_CODES = {1200: "03", 2400: "04", 4800: "05", 9600: "06", 19200: "07", 38400: "08", 57600: "09", 115200: "0A"}

# 4017+ range code -> (unit, low, high) of what the channel measures (p. 4-16).
INPUT_RANGES = {"07": ("mA", 4.0, 20.0), "08": ("V", -10.0, 10.0), "09": ("V", -5.0, 5.0), "0A": ("V", -1.0, 1.0),
                "0B": ("V", -0.5, 0.5), "0C": ("V", -0.15, 0.15), "0D": ("mA", -20.0, 20.0)}
CURRENT_SENSE_OHM = 125.0  # the 4017+'s current conversion resistor (Table 5.1's note): a loop reads I x 125 ohm
# 4024 output type -> (unit, low, high) (p. 6-20).
OUTPUT_TYPES = {"30": ("mA", 0.0, 20.0), "31": ("mA", 4.0, 20.0), "32": ("V", -10.0, 10.0)}
DATA = r"([+-]\d\d\.\d\d\d)"


def _format_byte(checksum: bool, data_format: int) -> str:
    """FF of $AA2 (Figure 4-1): bit 6 checksum, bits 1-0 data format (00 engineering units)."""
    return f"{(0x40 if checksum else 0) | (data_format & 3):02X}"


class _Module:
    """What both modules share: a command table of (regex on what follows the address, handler)."""

    name = ""
    commands: list = []

    def __init__(self, address: int, baudrate: int = 9600):
        self.address = address
        self.baud_code = BAUD_CODES[baudrate]
        self.type_code = "FF"  # TT of $AA2; per-channel ranges are read with $AA8C (the driver ignores TT)
        self.data_format = 0  # engineering units
        self.checksum = False  # set by the bus: the module's own setting, reported in $AA2
        self.reply_delay_s: float | None = None  # this module's replies this late (None: the bus's delay)

    def handle(self, body: str, now: float) -> str | None:
        aa, rest = body[1:3], body[:1] + body[3:]
        for pattern, method in self.commands:
            m = re.fullmatch(pattern, rest)
            if m:
                reply = method(self, aa, now, *m.groups())
                return reply
        return f"?{aa}"

    def config_status(self, aa, now):
        return f"!{aa}{self.type_code}{self.baud_code}{_format_byte(self.checksum, self.data_format)}"

    def module_name(self, aa, now):
        return f"!{aa}{self.name}"

    def host_alive(self, now: float) -> None:
        pass

    def tick(self, now: float) -> None:
        pass


class Adam4017(_Module):
    """ADAM-4017+: ``currents_ma()`` gives the 8 loop currents; raising means the module is silent."""

    name = "4017P"

    def __init__(self, address: int, currents_ma: Callable[[], Sequence[float]], ranges: Sequence[str] | None = None,
                 baudrate: int = 9600):
        super().__init__(address, baudrate)
        self._currents_ma = currents_ma
        self.ranges = list(ranges) if ranges is not None else ["07"] * 8  # set up for the transmitters
        self.over_range: str | None = None  # None, "value" (+99.999 everywhere) or "marker" (+999999)

    def _reading(self, channel: int, current_ma: float) -> str:
        if self.over_range == "value":
            return format_value(99.999)
        if self.over_range == "marker":
            return "+999999"
        unit, _, _ = INPUT_RANGES[self.ranges[channel]]
        # On a voltage range the loop current flows through the conversion resistor: the reading is in volts.
        return format_value(current_ma if unit == "mA" else current_ma * 1e-3 * CURRENT_SENSE_OHM)

    def _read(self, aa, now, channel=None):
        try:
            values = list(self._currents_ma())
        except Exception:  # the module is not measuring (an injected DAQ fault): it stays silent
            return None
        if channel is not None:
            return ">" + self._reading(int(channel), values[int(channel)])
        return ">" + "".join(self._reading(ch, v) for ch, v in enumerate(values))

    def _set_range(self, aa, now, channel, code):
        if code not in INPUT_RANGES:
            return f"?{aa}"
        self.ranges[int(channel)] = code
        return f"!{aa}"

    def _get_range(self, aa, now, channel):
        return f"!{aa}C{channel}R{self.ranges[int(channel)]}"

    commands = [
        (r"#", _read),
        (r"#([0-7])", _read),
        (r"\$2", _Module.config_status),
        (r"\$7C([0-7])R([0-9A-F]{2})", _set_range),
        (r"\$8C([0-7])", _get_range),
        (r"\$M", _Module.module_name),
    ]


class Adam4024(_Module):
    """ADAM-4024: 4 analog outputs (type 32, -10..+10 V, by default), EMS inputs and the communication watchdog."""

    name = "4024"

    def __init__(self, address: int, on_output: Callable[[list[float]], None] | None = None, now: float = 0.0,
                 watchdog_dialect: str = "X0X1", watchdog_action: str = "emergency_data",
                 output_types: Sequence[str] | None = None, baudrate: int = 9600):
        super().__init__(address, baudrate)
        if watchdog_dialect not in ("X0X1", "XY") or watchdog_action not in ("emergency_data", "hold"):
            raise ValueError(f"unknown watchdog dialect {watchdog_dialect!r} or action {watchdog_action!r}")
        self.watchdog_dialect = watchdog_dialect
        self.watchdog_action = watchdog_action
        self.output_types = list(output_types) if output_types is not None else ["32"] * 4
        self.outputs_v = [0.0] * 4  # powered up at 0 V
        self.startup_v = [0.0] * 4
        self.emergency_v = [0.0] * 4  # emergency-stop data (#AAECn)
        self.ems_flags = [False] * 4
        self.emergency_inputs = [False] * 4  # the emergency digital inputs, as wired
        self.watchdog_s = 0.0  # 0: off
        self.watchdog_tripped = False
        self._last_host_s = now
        self._on_output = on_output
        self.commands = self._commands()

    def _changed(self) -> None:
        if self._on_output is not None:
            self._on_output(list(self.outputs_v))

    def host_alive(self, now: float) -> None:
        self._last_host_s = now

    def tick(self, now: float) -> None:
        emergency = [self.ems_flags[n] and self.emergency_inputs[n] for n in range(4)]
        expired = self.watchdog_s > 0.0 and now - self._last_host_s > self.watchdog_s
        if expired and not self.watchdog_tripped:
            self.watchdog_tripped = True
            if self.watchdog_action == "emergency_data":
                emergency = [True] * 4
        if any(emergency):
            new = [self.emergency_v[n] if emergency[n] else self.outputs_v[n] for n in range(4)]
            if new != self.outputs_v:
                self.outputs_v = new
                self._changed()

    def _value(self, channel: int, text: str) -> float | None:
        v = parse_values(text, 1)
        _, low, high = OUTPUT_TYPES[self.output_types[channel]]
        if v is None or not (low <= v[0] <= high):
            return None
        return v[0]

    def _set_output(self, aa, now, channel, data):
        v = self._value(int(channel), data)
        if v is None:
            return f"?{aa}"  # out of the output type's range: refused, output unchanged
        self.watchdog_tripped = False  # the host drives the outputs again
        self.outputs_v[int(channel)] = v
        self._changed()
        return f"!{aa}"

    @staticmethod
    def _store(where: str):
        def store(self, aa, now, channel, data):
            v = self._value(int(channel), data)
            if v is None:
                return f"?{aa}"
            getattr(self, where)[int(channel)] = v
            return f"!{aa}"
        return store

    @staticmethod
    def _read_back(where: str):
        return lambda self, aa, now, channel: f"!{aa}{format_value(getattr(self, where)[int(channel)])}"

    def _set_type(self, aa, now, channel, code):
        if code not in OUTPUT_TYPES:
            return f"?{aa}"
        self.output_types[int(channel)] = code
        return f"!{aa}"

    def _get_type(self, aa, now, channel):
        return f"!{aa}C{channel}{self.output_types[int(channel)]}"

    def _set_ems(self, aa, now, channel, z):
        self.ems_flags[int(channel)] = z == "1"
        return f"!{aa}"

    def _get_ems(self, aa, now, channel):
        return f"!{aa}C{channel}{int(self.ems_flags[int(channel)])}"

    def _set_watchdog(self, aa, now, tenths):
        self.watchdog_s = int(tenths) * 0.1
        self._last_host_s = now
        return f"!{aa}"

    def _get_watchdog(self, aa, now):
        return f"!{aa}{round(self.watchdog_s * 10):04d}"

    def _commands(self) -> list:
        if self.watchdog_dialect == "X0X1":
            watchdog = [(r"\$X0(\d{4})", Adam4024._set_watchdog), (r"\$X1", Adam4024._get_watchdog)]
        else:
            watchdog = [(r"\$X(\d{4})", Adam4024._set_watchdog), (r"\$Y", Adam4024._get_watchdog)]
        return [
            (r"#C([0-3])" + DATA, Adam4024._set_output),
            (r"#SC([0-3])" + DATA, Adam4024._store("startup_v")),
            (r"#EC([0-3])" + DATA, Adam4024._store("emergency_v")),
            (r"\$2", _Module.config_status),
            (r"\$6C([0-3])", Adam4024._read_back("outputs_v")),
            (r"\$7C([0-3])R(\d\d)", Adam4024._set_type),
            (r"\$8C([0-3])", Adam4024._get_type),
            (r"\$AC([0-3])([01])", Adam4024._set_ems),
            (r"\$BC([0-3])", Adam4024._get_ems),
            (r"\$DC([0-3])", Adam4024._read_back("startup_v")),
            (r"\$EC([0-3])", Adam4024._read_back("emergency_v")),
            (r"\$M", _Module.module_name),
            *watchdog,
        ]


class AdamBus:
    """The RS-485 bus: frames from the host go to the module they address; replies go back."""

    def __init__(self, modules, checksum: bool, clock: Callable[[], float] = time.monotonic,
                 reply_delay_s: float = 0.0):
        self.modules = {m.address: m for m in modules}
        self.checksum = checksum
        self.clock = clock
        self.reply_delay_s = reply_delay_s
        self.garble_replies = 0
        self.drop_replies = 0
        self.noise_before_replies = 0  # replies preceded by a line of noise that ends in CR
        self.frames = 0  # frames received
        self.silent = 0  # frames that got no reply (bad checksum, garbage, no such module)
        self.received: list[tuple[float, str]] = []  # (time, body) of every frame a module took
        self._pending = b""
        self._late: list[tuple[float, bytes]] = []  # replies not yet due

    @property
    def checksum(self) -> bool:
        return self._checksum

    @checksum.setter
    def checksum(self, on: bool) -> None:
        self._checksum = on
        for m in self.modules.values():
            m.checksum = on

    def feed(self, data: bytes) -> bytes:
        """Take bytes from the host; return the bytes the modules answer now (late ones: ``take_due``)."""
        self._pending += data
        out = b""
        while b"\r" in self._pending:
            raw, self._pending = self._pending.split(b"\r", 1)
            out += self._frame(raw)
        if len(self._pending) > MAX_FRAME:
            self._pending = b""
        return out

    def take_due(self) -> bytes:
        """The late replies whose time has come."""
        now = self.clock()
        due = [wire for t, wire in self._late if t <= now]
        self._late = [(t, wire) for t, wire in self._late if t > now]
        return b"".join(due)

    def _frame(self, raw: bytes) -> bytes:
        self.frames += 1
        now = self.clock()
        body = unframe(raw, self.checksum)
        if body is None or len(body) < 3:
            self.silent += 1
            return b""
        try:
            module = self.modules.get(int(body[1:3], 16)) if body[0] in "#$%@" else None
        except ValueError:
            module = None
        if module is None:
            self.silent += 1
            return b""
        self.received.append((now, body))
        module.host_alive(now)
        reply = module.handle(body, now)
        if reply is None:
            self.silent += 1
            return b""
        if self.drop_replies > 0:
            self.drop_replies -= 1
            return b""
        wire = frame(reply, self.checksum)
        if self.garble_replies > 0:
            self.garble_replies -= 1
            # line noise: one character flipped and a stray byte before the reply
            mid = len(wire) // 2
            wire = b"\x7f" + wire[:mid] + bytes([wire[mid] ^ 0x11]) + wire[mid + 1:]
        if self.noise_before_replies > 0:
            self.noise_before_replies -= 1
            wire = b"\x00\xfe~z\r" + wire
        delay_s = module.reply_delay_s if module.reply_delay_s is not None else self.reply_delay_s
        if delay_s > 0.0:
            self._late.append((now + delay_s, wire))
            return b""
        return wire

    def tick(self) -> None:
        now = self.clock()
        for m in self.modules.values():
            m.tick(now)


class PtyPort:
    """A pseudo-terminal pair: the emulator holds the master, the host opens ``slave_path`` like a serial port."""

    def __init__(self):
        import tty

        self.master_fd, self.slave_fd = os.openpty()
        tty.setraw(self.slave_fd)  # no echo, no CR translation before a host sets the line up
        self.slave_path = os.ttyname(self.slave_fd)

    def close(self) -> None:
        for fd in (self.master_fd, self.slave_fd):
            try:
                os.close(fd)
            except OSError:
                pass


def serve_once(bus: AdamBus, fd: int, timeout_s: float = 0.02) -> None:
    """One turn of a bus on a file descriptor: answer what arrived, send late replies that are due, tick."""
    ready, _, _ = select.select([fd], [], [], timeout_s)
    if ready:
        reply = bus.feed(os.read(fd, 4096))
        if reply:
            os.write(fd, reply)
    late = bus.take_due()
    if late:
        os.write(fd, late)
    bus.tick()


class BusServer:
    """Runs a bus on a file descriptor in a thread until stopped; closing the fd unplugs the modules."""

    def __init__(self, bus: AdamBus, fd: int):
        self.bus = bus
        self.fd = fd
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="adam-emulator", daemon=True)
        self.error: str | None = None

    def start(self) -> "BusServer":
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                serve_once(self.bus, self.fd, 0.005)
            except OSError as e:  # the port went away
                self.error = str(e)
                return
