"""`qtsd run`: the daemon, the OS shell around the one runner (qtsd.runtime).

The loop itself is qtsd.runtime.runner on the monotonic clock with absolute
deadlines (the k-th cycle starts at t0 + k * period; a cycle that overruns is
recorded and the next deadline is the next one in the future, so there is
never a burst of catch-up cycles). What the operator asks for is the state
machine of qtsd.runtime.operator. This shell holds what only a process has:
start-up checks, signals, the realtime scheduler, the notify socket, the
control socket (served while the clock waits for the next deadline), the
journal check and the shutdown.

On the simulated plant the same loop runs in real time or ``speed`` times
faster: then the period on the wall is period_s / speed, and the plant's
clock is speed x the wall clock, paced (qtsd.runtime.clock): the simulated
plant waits for the loop, so a process that loses the CPU in a rehearsal
(SIGSTOP, a busy machine) does not leave the pumps running for speed times
as long. The loop notes each SIGCONT, so a stall is named as one.
"""

from __future__ import annotations

import os
import selectors
import signal
import socket
import time
from dataclasses import dataclass

from drivers import Driver, DriverError, make_driver

from qtsd import __version__
from qtsd.config import Config
from qtsd.control import build_controller
from qtsd.runtime.cycle import ControlCycle
from qtsd.errors import QtsdError
from qtsd.recording.writer import Recorder
from qtsd.recording.rotation import RotatingRecorder, SingleFileRecorder
from qtsd.runtime.clock import MonotonicClock
from qtsd.runtime.metadata import run_metadata
from qtsd.runtime.operator import Operator
from qtsd.runtime.reconnect import Reconnect
from qtsd.runtime.runner import Runner
from qtsd.safety import explain
from qtsd.safety.layer import SafetyLayer
from qtsd.scenario import load_scenario
from qtsd.plant.signals import OK, convert_channels, volts_for_flow
from qtsd.service.control_socket import ControlServer
from qtsd.service.journal import writer_of
from qtsd.service.notify import Notifier

FINAL_SLEEP_S = 0.002  # select() wakes with ms resolution; the last 2 ms are slept precisely
# Linux lets a poll/select timeout fire late by 0.1 % of its length (4 ms on a 4 s wait):
# waiting in slices of at most this long keeps that slack below 0.25 ms.
MAX_SELECT_S = 0.25
SHUTDOWN_COMPACT_WAIT_S = 0.5
JOURNAL_FLUSH_S = 0.3  # the last lines (the stop) get this long to reach the journal; within the 2 s of SIGTERM
# The shortest wall period the loop keeps. Measured on the 2-core test machine (`qtsd run --cycles 400`
# on the simulated plant, 4 s period): a cycle takes 1.1 ms (median), 4 ms (p99), up to 19 ms; at a 4 ms
# wall period 5 % of the deadlines were skipped, at 1 ms 90 %. Below this the loop cannot keep its
# period, and on an unpaced simulated plant every late cycle left more plant time to integrate (RK4 in
# 0.5 s steps), so the cycles grew without bound and a SIGTERM waited for minutes (the paced plant now
# integrates at most a period per cycle; a period the loop cannot keep still is not kept). 10 ms is 2.5 x the
# p99 cycle: the paper's 4 s period runs at most 400 x faster than real time.
MIN_PERIOD_WALL_S = 0.01


@dataclass
class Options:
    """How ``qtsd run`` was asked to run: speed, log, socket, cycles (the command line's, not the file's)."""

    speed: float = 1.0
    log_path: str | None = None  # one MCAP file
    log_dir: str | None = None  # or a directory: a file per run, named by its UTC start time
    socket_path: str | None = None
    max_cycles: int | None = None  # stop after this many cycles (tests, benchmarks)
    hil_dry_run: bool = False  # a hardware driver talks to `qtsd plant`: --speed is allowed
    # The plant's clock waits for the loop (qtsd.runtime.clock). None: on the simulated plant above speed 1.
    paced: bool | None = None


class Daemon:
    """``qtsd run``: the runner on the monotonic clock, with its start-up checks, socket, signals and shutdown."""

    def __init__(self, config: Config, driver: Driver, options: Options, log, metadata: dict[str, str],
                 notifier: Notifier | None = None, monotonic=time.monotonic, scenario=None):
        self.config = config
        self.driver = driver
        self.options = options
        self.log = log
        self.journal = writer_of(log)  # None for another logger (then nothing is counted)
        self._journal_dropped_seen = 0
        self.metadata = metadata
        self.notifier = notifier or Notifier()
        self.monotonic = monotonic
        self.period_s = config.controller.period_s
        self.period_wall_s = self.period_s / options.speed
        # the clock waits for each deadline in _wait_until, which serves the control socket meanwhile
        # At speed 1 the simulated plant follows the wall clock, so a stall is the real fault it would be
        # on the rig; faster, it is an artefact of a busy computer, and the plant waits for the loop.
        # A hardware driver's far end (`qtsd plant --speed`) keeps its own clock.
        self.paced = options.paced if options.paced is not None else (
            config.driver.kind == "sim" and options.speed > 1.0)
        self.clock = MonotonicClock(self.period_s, options.speed, wait=lambda deadline: self._wait_until(deadline),
                                    monotonic=monotonic, paced=self.paced)
        self.controller = build_controller(config)
        self.safety = SafetyLayer(config)
        self.cycle = ControlCycle(config, driver, self.controller, self.safety)
        ops = self.controller.model.operating_levels_m
        self.operator = Operator(config, self.safety, self.event, self.plant_time_s,
                                 lambda: self.cycle.applied_flows_m3s,
                                 setpoint_m=config.service.initial_setpoint_m or (float(ops[1]), float(ops[3])),
                                 controller=self.controller)
        self.reconnect = Reconnect(config.safety.reopen_backoff_s)
        self.reconnect.open = False  # until start() opens it
        # A cycle stalled before its write: judged by how old its measurement is for the plant. Paced, that
        # is the simulated plant's time, which moves at most one period per cycle; otherwise the wall's.
        stall_s = config.safety.stall_s or self.period_s
        self.runner = Runner(config, driver, self.cycle, self.clock, self.operator, self.event, scenario=scenario,
                             commit_every=1, reconnect=self.reconnect, observers=(self._after_cycle,),
                             stall_s=stall_s if self.paced else stall_s / options.speed,
                             stall_clock=self.clock.plant_time_s if self.paced else None)
        self.recorder = None
        self.server = None
        self._sel = selectors.DefaultSelector()
        self._wake_r = self._wake_w = None

    # The runner's state, as the status, the tests and the shutdown read it.
    k = property(lambda self: self.runner.k)
    t_s = property(lambda self: self.runner.t_s)
    last_record = property(lambda self: self.runner.last_record)
    last_timing = property(lambda self: self.runner.last_timing)
    deadlines_skipped = property(lambda self: self.runner.deadlines_skipped)
    _driver_open = property(lambda self: self.reconnect.open)

    @property
    def stopping(self) -> bool:
        return self.runner.stopping

    @stopping.setter
    def stopping(self, value: bool) -> None:
        self.runner.stopping = value

    # -- start-up ------------------------------------------------------------

    def start(self) -> None:
        """Start-up checks, then READY: driver open, outputs safe, every channel read and checked."""
        c = self.config
        path = self.options.socket_path if self.options.socket_path is not None else (
            os.environ.get("QTSD_SOCKET") or c.service.socket_path)
        svc = c.service
        # The socket first: it is what makes one daemon per plant. A start refused because another qtsd serves
        # it has touched neither that plant's DAQ (no safe outputs written under the running one) nor its log.
        self.server = ControlServer(path, svc.socket_mode, svc.socket_group, svc.max_request_bytes, svc.max_clients,
                                    svc.client_idle_s, self.handle, self._sel, self._log_error)
        safe = volts_for_flow(c.safety.safe_flows_m3s, c.pumps)
        try:
            self.driver.open()
            self.reconnect.reopened()
            self.driver.write_outputs_v(safe)
            raw = self.driver.read_channels_v()
        except DriverError as e:
            raise QtsdError(f"start-up: driver {c.driver.kind}: {e}") from None
        reading = convert_channels(raw, c.sensors)
        bad = [f"h{i + 1} {reading.currents_a[i] * 1e3:.2f} mA ({s})" for i, s in enumerate(reading.status) if s != OK]
        if bad:
            raise QtsdError(f"start-up: channel(s) not measuring: {', '.join(bad)}; check the transmitters and wiring")
        self.cycle.applied_flows_m3s = tuple(c.safety.safe_flows_m3s)
        self.cycle.outputs_held_v = list(safe)  # acknowledged above
        self.controller.reset()  # the first cycle starts the estimate from its measurement: no kick
        self.recorder = self.runner.recorder = self._open_recorder()
        self._install_signals()
        scheduling = self._realtime(c.service.realtime_priority)
        self.runner.start()  # the clock, and the loop's first span: a stop from here on is a stall
        self.event("start", f"qtsd {__version__}, driver {c.driver.kind}, period {self.period_s:g} s, "
                            f"speed {self.options.speed:g}, socket {path}, scheduler {scheduling}")
        self.notifier.ready(self.status_line())

    def _open_recorder(self):
        """``--log FILE``: one file. Otherwise the rotating recorder in ``--log-dir`` or recorder.directory.

        Either way a write error never reaches the loop: it becomes the alarm
        ``recorder_fault`` and recording degrades (qtsd.recording.rotation).
        """
        if self.options.log_path:
            try:
                return SingleFileRecorder(Recorder(self.options.log_path, time.time_ns(), self.metadata,
                                                   detail=self.config.recorder.detail))
            except OSError as e:
                raise QtsdError(f"log {self.options.log_path}: {e.strerror or e}") from None
        directory = self.options.log_dir or self.config.recorder.directory
        recorder = RotatingRecorder(directory, self.config.recorder, time.time_ns(), self.metadata)
        if recorder.fault is not None:
            self.log.warning("alarm", detail=f"recorder_fault: {recorder.fault}")
        return recorder

    def _realtime(self, priority: int | None) -> str:
        """Ask for SCHED_FIFO if configured and not already so; say which scheduler the loop runs under.

        Under the unit file systemd sets SCHED_FIFO itself (CPUSchedulingPolicy=) and its seccomp
        filter refuses the daemon's own sched_setscheduler: so read the policy before asking.
        """
        before = self._scheduler()
        if before.startswith("SCHED_FIFO"):
            return f"{before} (already set when started)"
        if priority is not None:
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            except OSError as e:
                self.log.warning("realtime_refused", detail=f"SCHED_FIFO {priority}: {e.strerror or e}; "
                                                            f"running on the {before} scheduler")
        return self._scheduler()

    @staticmethod
    def _scheduler() -> str:
        try:  # a seccomp filter (the unit's SystemCallFilter) may refuse even the question
            policy = os.sched_getscheduler(0)
            if policy == os.SCHED_FIFO:
                return f"SCHED_FIFO {os.sched_getparam(0).sched_priority}"
        except OSError:
            return "unknown"
        return "SCHED_RR" if policy == os.SCHED_RR else "normal"

    def plant_time_s(self) -> float:
        """The loop's time since start in plant seconds (the sim driver's clock)."""
        return self.clock.plant_time_s()

    def _install_signals(self) -> None:
        self._wake_r, self._wake_w = socket.socketpair()
        for s in (self._wake_r, self._wake_w):
            s.setblocking(False)
        signal.set_wakeup_fd(self._wake_w.fileno(), warn_on_full_buffer=False)
        self._sel.register(self._wake_r, selectors.EVENT_READ, self._drain_wakeup)
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, self._on_signal)
        # SIGCONT ends a stop (SIGSTOP, Ctrl-Z): the loop then knows it was stopped, not slow. A Python handler
        # must exist for its byte to reach the wakeup fd; the byte, not the handler, tells the loop (LoopGauge)
        signal.signal(signal.SIGCONT, lambda signum, frame: None)
        self.runner.gauge.poll_continued = self._read_wakeup
        # A vanished journal reader must be an EPIPE error the journal counts, never a signal that kills
        # the loop (Python ignores SIGPIPE already; say so here, whoever embeds this).
        signal.signal(signal.SIGPIPE, signal.SIG_IGN)

    def _on_signal(self, signum, frame) -> None:
        self.stopping = True
        self._stop_reason = signal.Signals(signum).name

    def _drain_wakeup(self, now: float) -> None:
        if self._read_wakeup():
            self.runner.gauge.continued()

    def _read_wakeup(self) -> bool:
        """Drain the signals' wakeup socket (a byte per signal, its number); whether a SIGCONT was among them."""
        continued = False
        while True:
            try:
                got = self._wake_r.recv(4096)
            except (BlockingIOError, InterruptedError):
                return continued
            if not got:
                return continued
            continued = continued or signal.SIGCONT in got

    # -- the loop --------------------------------------------------------------

    def run(self) -> None:
        self._stop_reason = "max_cycles"
        self.runner.run(self.options.max_cycles)

    def _wait_until(self, deadline: float) -> None:
        """Serve the control socket until the deadline, then sleep the last stretch precisely."""
        while not self.stopping:
            now = self.monotonic()
            remaining = deadline - now
            if remaining <= FINAL_SLEEP_S:
                if remaining > 0:
                    time.sleep(remaining)
                return
            self.server.serve_until(deadline - FINAL_SLEEP_S)
            timeout = 0.0 if self.server.busy else min(remaining - FINAL_SLEEP_S, MAX_SELECT_S)
            for key, _ in self._sel.select(timeout):
                try:
                    key.data(self.monotonic())
                except Exception as e:  # a bug in serving one client must never stop the loop
                    self.log.error("control_error", error=repr(e))
                    self.server.drop(key.fileobj)
            try:
                self.server.work(self.monotonic())
            except Exception as e:
                self.log.error("control_error", error=repr(e))
            self.server.sweep(self.monotonic())

    def _after_cycle(self, runner: Runner, t_s: float, record: dict, truth) -> None:
        """The runner's observer: the journal, the recorder alarm, the watchdog and the status."""
        self._check_journal(t_s)
        fault = self.recorder.fault
        self.safety.set_alarm("recorder_fault", fault is not None, f"recording degraded: {fault}")
        if self.config.service.log_every_cycle:
            self.log.info("cycle", t_s=round(t_s, 3), levels_m=record["levels_m"], flows_m3s=record["pump_flow_m3s"],
                          mode=record["mode"])
        self.notifier.watchdog()  # the loop is alive: a hung loop stops these and systemd restarts it
        self.notifier.status(self.status_line())

    def _check_journal(self, t_s: float) -> None:
        """The first line the journal drops is an event in the log (the journal itself cannot carry it)."""
        j = self.journal
        if j is None or j.dropped_lines == self._journal_dropped_seen:
            return
        if self._journal_dropped_seen == 0:
            self.event("journal_degraded", f"{j.error or 'the journal reader stalled'}: service log lines are "
                                           "dropped and counted (status journal_dropped_lines)", t_s)
        self._journal_dropped_seen = j.dropped_lines

    # -- operator commands -----------------------------------------------------

    def handle(self, request: dict) -> dict:
        return self.operator.handle(request, self.status)

    def status(self) -> dict:
        r = self.last_record or {}
        op = self.operator.status()
        return {
            "ok": True, "version": __version__, "mode": op["mode"], "cycle": self.k, "t_s": self.t_s,
            "setpoint_m": op["setpoint_m"], "manual_flows_m3s": op["manual_flows_m3s"],
            "levels_m": r.get("levels_m"), "estimate_m": r.get("estimate_m"), "pump_flow_m3s": r.get("pump_flow_m3s"),
            "output_mode": r.get("mode"), "alarms": op["alarms"], "trips": op["trips"],
            "alarm_list": op["alarm_list"], "pumps": self._pumps_why(r),
            "fault": r.get("fault"), "last_cycle": self.last_timing, "deadlines_skipped": self.deadlines_skipped,
            "journal_dropped_lines": self.journal.dropped_lines if self.journal else 0,
            "driver_open": self._driver_open,
            "experiment": op["experiment"],
        }

    def _pumps_why(self, record: dict) -> dict | None:
        """Why the pumps run as they do (qtsd.safety.explain), from the last record as the page has it."""
        if not record:
            return None
        m, lim = self.config.model, self.config.limits
        return explain.pump_story(record, m.gamma_a, m.gamma_b, lim.flow_min_m3s, lim.flow_max_m3s)

    def status_line(self) -> str:
        r = self.last_record
        setpoint_m = self.operator.setpoint_m
        if not r:
            return (f"{self.operator.mode}: starting, setpoint h2 {setpoint_m[0] * 1e3:.1f} mm, "
                    f"h4 {setpoint_m[1] * 1e3:.1f} mm")
        h, q = r["levels_m"], r["pump_flow_m3s"]
        mm = lambda v: "--" if v is None or v != v else f"{v * 1e3:.1f}"  # noqa: E731
        ml = lambda v: "--" if v is None or v != v else f"{v * 1e6:.2f}"  # noqa: E731
        return (f"{r['mode']}: h2 {mm(h[1])}/{mm(setpoint_m[0])} mm, h4 {mm(h[3])}/{mm(setpoint_m[1])} mm, "
                f"pumps {ml(q[0])} {ml(q[1])} ml/s, {len(self.safety.alarms)} alarm(s), "
                f"{len(self.safety.trips)} trip(s)")

    # -- events and shutdown ---------------------------------------------------

    def event(self, kind: str, detail: str, t_s: float | None = None, data: dict | None = None) -> None:
        """``detail``: a sentence (also for the journal); ``data``: the facts as fields (qtsd.runtime.events)."""
        t = self.plant_time_s() if t_s is None else t_s
        if self.recorder is not None:
            self.recorder.event(t, kind, detail, data)
        level = "warning" if kind in ("alarm", "trip", "fault", "driver_closed", "reconnect_failed") else "info"
        getattr(self.log, level)(kind, detail=detail, t_s=round(t, 3))

    def _log_error(self, kind: str, **fields) -> None:
        self.log.error(kind, **fields)

    def shutdown(self) -> None:
        """Outputs to the safe state, log closed, socket removed. Safe to call after a failed start."""
        reason = getattr(self, "_stop_reason", "stopped")
        self.notifier.stopping(f"stopping ({reason})")
        safe = volts_for_flow(self.config.safety.safe_flows_m3s, self.config.pumps)
        # The stop event says "safe" only when the driver acknowledged the safe outputs (now, or before the
        # driver was closed with nothing else written since).
        confirmed = self.cycle.outputs_held_v == list(safe)
        if self._driver_open:
            try:
                self.driver.write_outputs_v(safe)
                confirmed = True
            except DriverError as e:
                self.log.error("fault", detail=f"could not write the safe state on the way out: {e}")
            truth = self.driver.plant_truth()
            if truth is not None and self.recorder is not None:  # the plant's own view of the stop
                self.recorder.write("/qtsd/sim/plant", truth["t_s"], truth)
            try:
                self.driver.close()
            except DriverError:
                pass
            self.reconnect.open = False
        if self.clock.t0 is not None:
            cycles = self.k - self.deadlines_skipped
            outputs = ("outputs in the safe state" if confirmed else
                       "safe_unconfirmed: the safe outputs could not be written, the pump outputs are unknown")
            # its fields say what the pumps were left with, for the page (which otherwise has the last cycle's)
            wrote = ({"mode": "safe", "flows_m3s": list(self.config.safety.safe_flows_m3s)} if confirmed else
                     {"mode": "safe_unconfirmed"})
            self.event("stop", f"{reason}: {outputs} after {cycles} cycle(s), "
                               f"{self.deadlines_skipped} deadline(s) skipped, "
                               f"{self.journal.dropped_lines if self.journal else 0} journal line(s) dropped", data=wrote)
        if self.recorder is not None:
            # SIGTERM must be done within 2 s: do not wait out the compaction of the last file (a
            # compaction cut short leaves the file as it was, complete and readable, only larger).
            self.recorder.close(wait_s=SHUTDOWN_COMPACT_WAIT_S)
        if self.server is not None:
            self.server.close()
        self.runner.gauge.close()
        self.notifier.close()
        if self.journal is not None:
            self.journal.flush(JOURNAL_FLUSH_S)


def serve(config: Config, options: Options, scenario_path: str | None, log) -> int:
    """Run the daemon until SIGTERM/SIGINT (or ``options.max_cycles``); returns the exit status."""
    if config.driver.kind != "sim" and scenario_path:
        raise QtsdError("--scenario is for the simulated driver (driver.kind = \"sim\") only")
    if config.driver.kind != "sim" and options.speed != 1.0 and not options.hil_dry_run:
        raise QtsdError(f"--speed with driver {config.driver.kind!r} would run a real plant's controller "
                        f"{options.speed:g} times too fast; add --hil-dry-run if the far end is `qtsd plant --speed`")
    if options.socket_path == "":
        raise QtsdError("--socket: an empty path; give the control socket's path, or leave --socket out for "
                        "$QTSD_SOCKET or service.socket_path")
    period_wall_s = config.controller.period_s / options.speed
    if not period_wall_s >= MIN_PERIOD_WALL_S:
        raise QtsdError(f"--speed {options.speed:g} gives a wall period of {period_wall_s:.3g} s; the loop keeps "
                        f"periods of {MIN_PERIOD_WALL_S:g} s and longer: with controller.period_s = "
                        f"{config.controller.period_s:g} s, --speed at most {config.controller.period_s / MIN_PERIOD_WALL_S:g}")
    scenario = load_scenario(scenario_path) if config.driver.kind == "sim" else None
    holder: dict = {}
    driver = make_driver(config, scenario, lambda: holder["daemon"].plant_time_s())
    metadata = run_metadata(config, config.controller.kind, mode="daemon", scenario=scenario)
    daemon = holder["daemon"] = Daemon(config, driver, options, log, metadata, scenario=scenario)
    try:
        daemon.start()
        daemon.run()
    finally:
        daemon.shutdown()
    return 0
