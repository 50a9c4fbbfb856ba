"""An emulator of an ADAM-4017+ (analog inputs, 4-20 mA range) and an ADAM-4024 (analog outputs).

It speaks the documented ASCII command subset qtsd uses, on a file
descriptor (a pseudo-terminal's master, or a real serial port):

    ADAM-4017+   #AA      -> >(8 x +dd.ddd mA)      read all channels
                 #AAn     -> >+dd.ddd               read channel n
                 $AAM     -> !AA4017P               module name
    ADAM-4024    #AACn(d) -> !AA                    set output n to d volts (0-10 V)
                 #AAECn(d)-> !AA                    set the emergency-stop (safe) value of output n
                 $AAX0tttt-> !AA                    arm the communication watchdog, tttt x 0.1 s (0000 = off)
                 $AAX1    -> !AAtttt                read the watchdog setting
                 $AA6Cn   -> !AA+dd.ddd             last value of output n
                 $AAM     -> !AA4024                module name
    both         ~**      -> (none)                 host OK: resets the watchdog

A command the module does not know gets ?AA. A frame that is not ASCII,
has a wrong checksum, or names no module on the bus gets no reply at all,
as on the real bus. When the host is silent for longer than the armed
watchdog time, the ADAM-4024 drives its outputs to their safe values. For
tests, ``garble_replies`` corrupts the next replies, ``drop_replies``
swallows them and ``noise_before_replies`` puts a line of noise before them.
"""

from __future__ import annotations

import os
import select
import threading
import time
from typing import Callable, Sequence

from .adam_protocol import format_value, frame, parse_values, unframe

MAX_FRAME = 64  # longer runs without CR are line noise, dropped


class Adam4017:
    """Analog input module: ``currents_ma()`` gives the 8 channel currents; raising means no reply."""

    name = "4017P"

    def __init__(self, address: int, currents_ma: Callable[[], Sequence[float]]):
        self.address = address
        self._currents_ma = currents_ma

    def handle(self, body: str, now: float) -> str | None:
        aa = body[1:3]
        rest = body[3:]
        if body[0] == "#" and rest in ("",) + tuple("01234567"):
            try:
                values = list(self._currents_ma())
            except Exception:  # the module is not measuring (an injected DAQ fault): it stays silent
                return None
            if rest:
                return ">" + format_value(values[int(rest)])
            return ">" + "".join(format_value(v) for v in values)
        if body[0] == "$" and rest == "M":
            return f"!{aa}{self.name}"
        return f"?{aa}"

    def host_alive(self, now: float) -> None:
        pass

    def tick(self, now: float) -> None:
        pass


class Adam4024:
    """Analog output module, 4 voltage outputs of 0-10 V, with the host watchdog and safe values."""

    name = "4024"
    RANGE_V = (0.0, 10.0)

    def __init__(self, address: int, on_output: Callable[[list[float]], None] | None = None, now: float = 0.0):
        self.address = address
        self.outputs_v = [0.0] * 4  # powered up at 0 V
        self.safe_v = [0.0] * 4
        self.watchdog_s = 0.0  # 0: not armed
        self.watchdog_tripped = False
        self._last_host_s = now
        self._on_output = on_output

    def _set(self, channel: int, volts: float) -> None:
        self.outputs_v[channel] = volts
        if self._on_output is not None:
            self._on_output(list(self.outputs_v))

    def host_alive(self, now: float) -> None:
        self._last_host_s = now

    def tick(self, now: float) -> None:
        if self.watchdog_s > 0.0 and not self.watchdog_tripped and now - self._last_host_s > self.watchdog_s:
            self.watchdog_tripped = True
            self.outputs_v = list(self.safe_v)
            if self._on_output is not None:
                self._on_output(list(self.outputs_v))

    def _value(self, text: str) -> float | None:
        v = parse_values(text, 1)
        if v is None or not (self.RANGE_V[0] <= v[0] <= self.RANGE_V[1]):
            return None
        return v[0]

    def handle(self, body: str, now: float) -> str | None:
        aa, rest = body[1:3], body[3:]
        ok, bad = f"!{aa}", f"?{aa}"
        if body[0] == "#" and len(rest) == 9 and rest[0] == "C" and rest[1] in "0123":
            v = self._value(rest[2:])
            if v is None:
                return bad
            self.watchdog_tripped = False  # the host drives the outputs again
            self._set(int(rest[1]), v)
            return ok
        if body[0] == "#" and len(rest) == 10 and rest[:2] == "EC" and rest[2] in "0123":
            v = self._value(rest[3:])
            if v is None:
                return bad
            self.safe_v[int(rest[2])] = v
            return ok
        if body[0] == "$" and len(rest) == 6 and rest[:2] == "X0" and rest[2:].isdigit():
            self.watchdog_s = int(rest[2:]) * 0.1
            return ok
        if body[0] == "$" and rest == "X1":
            return f"{ok}{round(self.watchdog_s * 10):04d}"
        if body[0] == "$" and len(rest) == 3 and rest[:2] == "6C" and rest[2] in "0123":
            return ok + format_value(self.outputs_v[int(rest[2])])
        if body[0] == "$" and rest == "M":
            return f"!{aa}{self.name}"
        return bad


class AdamBus:
    """The RS-485 bus: frames from the host go to the module they address; replies go back."""

    def __init__(self, modules, checksum: bool, clock: Callable[[], float] = time.monotonic):
        self.modules = {m.address: m for m in modules}
        self.checksum = checksum
        self.clock = clock
        self.garble_replies = 0
        self.drop_replies = 0
        self.noise_before_replies = 0  # replies preceded by a line of noise that ends in CR
        self.frames = 0  # frames received
        self.silent = 0  # frames that got no reply (bad checksum, garbage, no such module)
        self._pending = b""

    def feed(self, data: bytes) -> bytes:
        """Take bytes from the host; return the bytes the modules answer."""
        self._pending += data
        out = b""
        while b"\r" in self._pending:
            raw, self._pending = self._pending.split(b"\r", 1)
            out += self._frame(raw)
        if len(self._pending) > MAX_FRAME:
            self._pending = b""
        return out

    def _frame(self, raw: bytes) -> bytes:
        self.frames += 1
        now = self.clock()
        body = unframe(raw, self.checksum)
        if body is None or len(body) < 3:
            self.silent += 1
            return b""
        if body == "~**":  # host OK to every module; no reply by definition
            for m in self.modules.values():
                m.host_alive(now)
            return b""
        try:
            module = self.modules.get(int(body[1:3], 16)) if body[0] in "#$~%@" else None
        except ValueError:
            module = None
        if module is None:
            self.silent += 1
            return b""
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
                ready, _, _ = select.select([self.fd], [], [], 0.02)
                if ready:
                    reply = self.bus.feed(os.read(self.fd, 4096))
                    if reply:
                        os.write(self.fd, reply)
                self.bus.tick()
            except OSError as e:  # the port went away
                self.error = str(e)
                return
