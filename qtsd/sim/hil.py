"""`qtsd plant`: the simulated plant in real time behind emulated ADAM modules on a serial line.

A hardware-in-the-loop dry run: `qtsd run` with the `adam` driver on the
other end of the line cannot tell this from the lab rig. The plant's
transmitters feed the emulated ADAM-4017+, the emulated ADAM-4024 drives
its pumps, the scenario's events (leaks, valves, pump and sensor faults)
happen here on the plant side, and its true state can be logged. Module
addresses, channels and checksums come from the configuration's [driver]
table when it is an `adam` one (the defaults otherwise), so both ends agree.
Closing the port (stopping this command) is unplugging the modules.
"""

from __future__ import annotations

import os
import select
import signal
import time
from pathlib import Path

from drivers.adam import AdamDriverSection
from drivers.adam_emulator import INPUT_RANGES, Adam4017, Adam4024, AdamBus, PtyPort
from drivers.base import DriverError
from drivers.sim import SimDriver

from qtsd.config import Config, DriverSection
from qtsd.errors import QtsdError
from qtsd.runtime.clock import MonotonicClock
from qtsd.runtime.metadata import run_metadata
from qtsd.scenario import Scenario

LOG_PERIOD_S = 1.0  # the plant's true state is logged once a second


class EmulatedRig:
    """The simulated plant wired to an ADAM-4017+ and an ADAM-4024 on one bus (no I/O of its own)."""

    def __init__(self, scenario: Scenario, config: Config, clock=time.monotonic, speed: float = 1.0,
                 watchdog_dialect: str = "X0X1", input_range: str = "07"):
        self.adam = config.driver if config.driver.kind == "adam" else AdamDriverSection(kind="adam")
        self._clock = clock
        self.speed = speed  # plant seconds per wall second (the modules' watchdog keeps wall time)
        # The plant's time and its log schedule: the runner's monotonic clock, one "cycle" per logged state.
        self.time = MonotonicClock(LOG_PERIOD_S, speed, monotonic=clock)
        self.time.start()
        self.t0 = self.time.t0
        sim_config = config.model_copy(update={"driver": DriverSection()})
        self.plant = SimDriver(scenario, sim_config, self.t_s)
        self.plant.open()
        self._shunt_ohm = config.sensors.shunt_resistance_ohm
        self.ai = Adam4017(self.adam.input_address, self._currents_ma, ranges=[input_range] * 8)
        self.ao = Adam4024(self.adam.output_address, self._drive_pumps, now=clock(), watchdog_dialect=watchdog_dialect)
        self.bus = AdamBus([self.ai, self.ao], self.adam.checksum, clock)

    def begin_faults(self, late_s: float | None, late_module: str, over_range: str | None) -> dict:
        """Late replies (of "both", "4017" or "4024") and over-range readings from now on; returns what."""
        for module, name in ((self.ai, "4017"), (self.ao, "4024")):
            if late_module in ("both", name):
                module.reply_delay_s = late_s or 0.0
        self.ai.over_range = over_range
        return {"late_replies_s": late_s, "late_module": late_module, "over_range": over_range}

    def t_s(self) -> float:
        return self.time.plant_time_s()

    def _currents_ma(self) -> list[float]:
        volts = self.plant.read_channels_v()  # a scenario daq_error raises: the module goes silent
        ma = [0.0] * 8
        for ch, v in zip(self.adam.input_channels, volts):
            ma[ch] = v / self._shunt_ohm * 1e3
        return ma

    def _drive_pumps(self, outputs_v: list[float]) -> None:
        try:
            self.plant.write_outputs_v([outputs_v[ch] for ch in self.adam.output_channels])
        except DriverError:
            pass  # a non-finite value cannot come from the +dd.ddd protocol; nothing to drive


def _open_line(args):
    """(fd, path shown to the user, cleanup) for --pty or --port."""
    if args.pty:
        pty = PtyPort()
        return pty.master_fd, pty.slave_path, pty.close
    import serial

    try:
        port = serial.Serial(args.port, args.baudrate, timeout=0)
    except (serial.SerialException, OSError, ValueError) as e:
        raise QtsdError(f"{args.port}: cannot open the serial port: {e}") from None
    return port.fileno(), args.port, port.close


def _link(target: str, link: Path) -> None:
    """Point ``link`` at ``target`` atomically (a restarted plant replaces the old link)."""
    if link.exists() and not link.is_symlink():
        raise QtsdError(f"{link}: exists and is not a symlink; refusing to replace it")
    tmp = link.with_name(link.name + f".{os.getpid()}.tmp")
    try:
        os.symlink(target, tmp)
        os.replace(tmp, link)
    except OSError as e:
        raise QtsdError(f"{link}: cannot create the link: {e.strerror or e}") from None


def _rig_of(args, scenario: Scenario, config: Config) -> EmulatedRig:
    """The emulated rig that the command line asks for, or QtsdError naming the option."""
    if args.speed <= 0:
        raise QtsdError(f"--speed must be > 0, got {args.speed:g}")
    input_range = getattr(args, "input_range", "07").upper()
    if input_range not in INPUT_RANGES:
        raise QtsdError(f"--input-range {input_range!r}: not an ADAM-4017+ range code ({', '.join(INPUT_RANGES)})")
    return EmulatedRig(scenario, config, speed=args.speed, watchdog_dialect=getattr(args, "watchdog_dialect", "X0X1"),
                       input_range=input_range)


def _plant_log(path: str | None, config: Config, scenario: Scenario):
    """The recorder of the plant's true state (``--log``), or None."""
    if not path:
        return None
    from qtsd.recording.writer import Recorder

    recorder = Recorder(path, time.time_ns(), run_metadata(config, "none (plant side)", scenario=scenario))
    recorder.commit()  # as the daemon's: what is committed survives a SIGKILL
    return recorder


class _PlantSide:
    """One run of the plant on its line: the bus served, the faults begun, the watchdog and the state logged."""

    def __init__(self, rig: EmulatedRig, recorder, fd: int, path: str, args):
        self.rig, self.recorder, self.fd, self.path = rig, recorder, fd, path
        self.late_s, self.over_range = getattr(args, "late_replies_s", None), getattr(args, "over_range", None)
        self.late_module = getattr(args, "late_module", "both")
        self.faults_from_s, self.faults_on = getattr(args, "faults_from_s", None), False
        # the plant's states logged so far (the next is due at logged * LOG_PERIOD_S); the watchdog as last seen
        self.logged, self.tripped = 0, False

    def serve_line(self) -> None:
        """The modules' turn: a request read and answered, late replies sent, the watchdog's clock moved."""
        rig, fd = self.rig, self.fd
        ready, _, _ = select.select([fd], [], [], 0.02)
        if ready:
            try:
                data = os.read(fd, 4096)
            except OSError as e:
                raise QtsdError(f"{self.path}: the line failed: {e.strerror or e}") from None
            reply = rig.bus.feed(data)
            if reply:
                os.write(fd, reply)
        late = rig.bus.take_due()
        if late:
            os.write(fd, late)
        rig.bus.tick()

    def begin_faults_when_due(self, t: float, asked: bool) -> None:
        """--late-replies-s and --over-range from --faults-from-s on, or from SIGUSR1 (``asked``)."""
        begin = asked or (self.faults_from_s is not None and t >= self.faults_from_s)
        if self.faults_on or not (self.late_s or self.over_range) or not begin:
            return
        self.faults_on = True
        what = self.rig.begin_faults(self.late_s, self.late_module, self.over_range)
        if self.recorder:
            self.recorder.event(t, "faults_on", f"faults on: replies of {what['late_module']} late by "
                                f"{what['late_replies_s'] or 0:g} s, over-range inputs: {what['over_range'] or 'no'}",
                                what)
        print(f"qtsd plant: t={t:.1f} s: faults on: {what}", flush=True)

    def watch_watchdog(self, t: float) -> None:
        """Say when the ADAM-4024's watchdog expires (the host went silent) and when the host is back."""
        if self.rig.ao.watchdog_tripped == self.tripped:
            return
        self.tripped = self.rig.ao.watchdog_tripped
        what = ("host silent: watchdog expired, outputs at their emergency-stop data" if self.tripped
                else "host back: pumps driven again")
        print(f"qtsd plant: t={t:.1f} s: {what}", flush=True)
        if self.recorder:
            self.recorder.event(t, "watchdog_tripped" if self.tripped else "watchdog_cleared", what)
            self.recorder.commit()

    def log_state_when_due(self, t: float) -> None:
        rig = self.rig
        if self.recorder and rig.time.monotonic() >= rig.time.deadline(self.logged):
            self.recorder.write("/qtsd/sim/plant", t, rig.plant.plant_state())
            self.recorder.commit()  # once a second: a killed plant loses at most the last second
            self.logged += 1 + rig.time.missed_after(self.logged)  # absolute deadlines: a late state is not caught up


def run_plant(args, scenario: Scenario, config: Config) -> None:
    rig = _rig_of(args, scenario, config)
    duration_s = args.duration_s if args.duration_s is not None else scenario.duration_s
    fd, path, close_line = _open_line(args)  # first: a missing port must not leave a log behind
    recorder = _plant_log(args.log, config, scenario)
    link = Path(args.link) if args.link else None
    stop = {"now": False}

    def _stop(*_):
        stop["now"] = True

    def _faults(*_):
        stop["faults"] = True

    previous = signal.signal(signal.SIGTERM, _stop)
    previous_usr1 = signal.signal(signal.SIGUSR1, _faults)
    try:
        if link is not None:
            _link(path, link)
        print(path, flush=True)  # first line: the port to give `qtsd run` (scripts read it)
        a = rig.adam
        print(f"qtsd plant: ADAM-4017+ at {a.input_address:02X}, ADAM-4024 at {a.output_address:02X}, "
              f"checksum {'on' if a.checksum else 'off'}, watchdog {rig.ao.watchdog_dialect}"
              + (f", linked at {link}" if link else "")
              + f"; running {duration_s:g} s (Ctrl-C stops)", flush=True)
        if recorder:
            recorder.event(0.0, "start", f"simulated ADAM plant on {path}", {"port": path})
            recorder.commit()
        side = _PlantSide(rig, recorder, fd, path, args)
        while not stop["now"] and rig.t_s() < duration_s:
            side.serve_line()
            t = rig.t_s()
            side.begin_faults_when_due(t, bool(stop.get("faults")))
            side.watch_watchdog(t)
            side.log_state_when_due(t)
    except KeyboardInterrupt:
        pass
    finally:
        signal.signal(signal.SIGTERM, previous)
        signal.signal(signal.SIGUSR1, previous_usr1)
        close_line()  # unplugged
        if link is not None and link.is_symlink() and os.readlink(link) == path:
            link.unlink()
        if recorder:
            recorder.event(rig.t_s(), "stop", "the plant stopped")
            recorder.close()
