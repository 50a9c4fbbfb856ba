"""The service log: structlog, JSON lines for the journal, readable lines on a terminal.

One line per event (start, command, alarm, trip, fault, reconnect, stop);
one per cycle only when ``service.log_every_cycle`` asks for it.
"""

from __future__ import annotations

import sys

import structlog


def configure(stream=None) -> structlog.typing.FilteringBoundLogger:
    stream = stream or sys.stderr
    on_terminal = hasattr(stream, "isatty") and stream.isatty()
    renderer = structlog.dev.ConsoleRenderer(colors=False) if on_terminal else structlog.processors.JSONRenderer()
    structlog.configure(
        processors=[
            structlog.processors.add_log_level,
            structlog.processors.TimeStamper(fmt="iso", utc=True),
            renderer,
        ],
        logger_factory=structlog.PrintLoggerFactory(file=stream),
        cache_logger_on_first_use=False,
    )
    return structlog.get_logger("qtsd")
