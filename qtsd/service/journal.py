"""The service log: structlog, JSON lines for the journal, readable lines on a terminal.

One line per event (start, command, alarm, trip, fault, reconnect, stop);
one per cycle only when ``service.log_every_cycle`` asks for it.

The journal is a side channel: the loop must keep its period whatever
happens to stderr. Its reader may go away (EPIPE; Python ignores SIGPIPE,
so that comes as an exception, not a signal), its disk may fill (ENOSPC),
or it may stall (a full pipe blocks the writer). So the lines are handed to
a writer thread through a bounded queue: a line that cannot be queued or
written is dropped and counted (``JournalWriter.dropped_lines``), and the
daemon reports the count in its status, its log and its stop event.
"""

from __future__ import annotations

import collections
import os
import sys
import threading

import structlog

MAX_QUEUED_LINES = 256  # lines held while the reader stalls (a few minutes of events); the rest are dropped


class JournalWriter:
    """A structlog logger (``msg`` and the level names) that never blocks the loop nor raises."""

    def __init__(self, fd: int, max_queued: int = MAX_QUEUED_LINES):
        self._fd = fd
        self._max_queued = max_queued
        self._queue: collections.deque[bytes] = collections.deque()
        self._wake = threading.Condition()
        self._writing = False
        self.dropped_lines = 0
        self.error: str | None = None  # the first write failure: what broke the journal
        self._thread = threading.Thread(target=self._run, name="qtsd-journal", daemon=True)
        self._thread.start()

    def msg(self, message: str) -> None:
        with self._wake:
            if len(self._queue) >= self._max_queued:
                self.dropped_lines += 1
                return
            self._queue.append(message.encode("utf-8", "replace") + b"\n")
            self._wake.notify()

    debug = info = warn = warning = error = critical = exception = fatal = failure = log = msg

    def _run(self) -> None:
        while True:
            with self._wake:
                while not self._queue:
                    self._writing = False
                    self._wake.notify_all()
                    self._wake.wait()
                line = self._queue.popleft()
                self._writing = True
            try:
                while line:
                    line = line[os.write(self._fd, line):]
            except OSError as e:
                with self._wake:
                    self.dropped_lines += 1
                    if self.error is None:
                        self.error = f"stderr: {e.strerror or e}"

    def flush(self, timeout_s: float) -> bool:
        """Wait up to ``timeout_s`` for the queued lines to be written (or dropped); True if they were."""
        with self._wake:
            return self._wake.wait_for(lambda: not self._queue and not self._writing, timeout_s)


def configure(stream=None) -> structlog.typing.FilteringBoundLogger:
    stream = stream or sys.stderr
    on_terminal = hasattr(stream, "isatty") and stream.isatty()
    renderer = structlog.dev.ConsoleRenderer(colors=False) if on_terminal else structlog.processors.JSONRenderer()
    try:
        stream.flush()  # what Python wrote to it so far comes first
    except (OSError, ValueError):
        pass
    writer = JournalWriter(stream.fileno())
    processors = [
        structlog.processors.add_log_level,
        structlog.processors.TimeStamper(fmt="iso", utc=True),
        renderer,
    ]
    return structlog.make_filtering_bound_logger(0)(writer, processors, {})


def writer_of(log) -> JournalWriter | None:
    """The journal writer behind a logger from configure() (structlog's documented ``_logger``), else None."""
    writer = getattr(log, "_logger", None)
    return writer if isinstance(writer, JournalWriter) else None
