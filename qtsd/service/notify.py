"""systemd's notify protocol (sd_notify(3)) without libsystemd: one datagram per message.

``NOTIFY_SOCKET`` names a Unix datagram socket (a path, or ``@name`` in the
abstract namespace). Without it (not under systemd) every call does nothing.
``WATCHDOG_USEC`` says whether and how often systemd expects WATCHDOG=1.
"""

from __future__ import annotations

import os
import socket


class Notifier:
    """systemd's notify socket: READY, STOPPING, the status line and the watchdog's pings."""

    def __init__(self, environ=os.environ):
        address = environ.get("NOTIFY_SOCKET", "")
        self.address = "\0" + address[1:] if address.startswith("@") else address
        usec = environ.get("WATCHDOG_USEC", "")
        self.watchdog_s = int(usec) / 1e6 if usec.isdigit() and int(usec) > 0 else None
        self._sock = None
        self.error: str | None = None  # the last send failure, for the status line
        if self.address:
            self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
            self._sock.setblocking(False)

    @property
    def enabled(self) -> bool:
        return self._sock is not None

    def send(self, *fields: str) -> None:
        """Send "KEY=value" fields in one datagram; a full or vanished socket never stops the loop."""
        if self._sock is None:
            return
        try:
            self._sock.sendto("\n".join(fields).encode(), self.address)
            self.error = None
        except OSError as e:
            self.error = f"notify socket {self.address!r}: {e.strerror or e}"

    def ready(self, status: str) -> None:
        self.send("READY=1", f"STATUS={status}", f"MAINPID={os.getpid()}")

    def watchdog(self) -> None:
        self.send("WATCHDOG=1")

    def status(self, status: str) -> None:
        self.send(f"STATUS={status}")

    def stopping(self, status: str) -> None:
        self.send("STOPPING=1", f"STATUS={status}")

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None
