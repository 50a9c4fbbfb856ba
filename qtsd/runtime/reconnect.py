"""When to reopen a driver that failed: a doubling back-off in plant seconds.

A simulated DAQ lives on the plant's clock (the same as the wall's at speed
1), so the back-off is counted on the cycle times the runner passes in.
"""

from __future__ import annotations


class Reconnect:
    """The reopen schedule of a failed driver: the first back-off, doubled per failure up to the most."""

    def __init__(self, backoff_s: tuple[float, float]):
        self.first_s, self.max_s = float(backoff_s[0]), float(backoff_s[1])
        self.backoff_s = self.first_s
        self.open = True  # the driver is open
        self.reopen_at_s = 0.0

    def due(self, t_s: float) -> bool:
        """The driver is closed and its next try is due."""
        return not self.open and t_s >= self.reopen_at_s

    def _next_try(self, t_s: float) -> float:
        wait_s = self.backoff_s
        self.reopen_at_s = t_s + wait_s
        self.backoff_s = min(self.backoff_s * 2, self.max_s)
        return wait_s

    def closed(self, t_s: float) -> float:
        """The driver failed and was closed at t_s; returns how long until the next try."""
        self.open = False
        return self._next_try(t_s)

    def failed(self, t_s: float) -> float:
        """A reopen failed at t_s; returns how long until the next try."""
        return self._next_try(t_s)

    def reopened(self) -> None:
        """The driver opened again."""
        self.open = True

    def healthy(self) -> None:
        """A cycle read and wrote without a driver error: the next failure waits the first back-off again."""
        self.backoff_s = self.first_s
