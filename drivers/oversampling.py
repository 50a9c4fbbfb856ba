"""Oversampling: N reads of the four inputs per cycle, combined by mean or median, with the time it took."""

from __future__ import annotations

import time
from typing import Sequence

from qtsd.plant.signals import combine_samples_v

from .base import Driver


class Oversampled(Driver):
    """Wraps a driver; ``last_read_s`` / ``last_write_s`` are the wall times of the last read and write.

    With one sample it is only the timing, so the daemon can log every
    hardware driver's I/O cost the same way. Other attributes are the
    wrapped driver's.
    """

    def __init__(self, inner: Driver, samples: int, method: str):
        if samples < 1:
            raise ValueError(f"oversampling needs at least 1 sample, got {samples}")
        self.inner = inner
        self.samples = samples
        self.method = method
        self.name = inner.name
        self.last_read_s = 0.0
        self.last_write_s = 0.0

    def __getattr__(self, name):  # only called for attributes the wrapper does not have
        if name == "inner":
            raise AttributeError(name)
        return getattr(self.inner, name)

    @property
    def input_resolution_v(self) -> float | None:
        """The wrapped driver's: a mean of N readings is not taken as a finer step (the check stays as strict)."""
        return self.inner.input_resolution_v

    def plant_truth(self) -> dict | None:
        return self.inner.plant_truth()

    def open(self) -> None:
        self.inner.open()

    def close(self) -> None:
        self.inner.close()

    def read_channels_v(self) -> tuple[float, float, float, float]:
        started = time.perf_counter()
        if self.samples == 1:
            v = self.inner.read_channels_v()
        else:
            v = combine_samples_v([self.inner.read_channels_v() for _ in range(self.samples)], self.method)
        self.last_read_s = time.perf_counter() - started
        return (v[0], v[1], v[2], v[3])

    def write_outputs_v(self, volts: Sequence[float]) -> None:
        started = time.perf_counter()
        self.inner.write_outputs_v(volts)
        self.last_write_s = time.perf_counter() - started
