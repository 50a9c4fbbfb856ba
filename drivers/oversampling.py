"""Oversampling: N reads of the four inputs per cycle, combined by mean or median, with the time it took."""

from __future__ import annotations

import time
from typing import Sequence

from qtsd.signals import combine_samples_v

from .base import Driver


class Oversampled(Driver):
    """Wraps a driver; ``last_read_s`` is the wall time of the last (oversampled) read, its cost."""

    def __init__(self, inner: Driver, samples: int, method: str):
        if samples < 1:
            raise ValueError(f"oversampling needs at least 1 sample, got {samples}")
        self.inner = inner
        self.samples = samples
        self.method = method
        self.name = inner.name
        self.last_read_s = 0.0

    def open(self) -> None:
        self.inner.open()

    def close(self) -> None:
        self.inner.close()

    def read_channels_v(self) -> tuple[float, float, float, float]:
        started = time.perf_counter()
        burst = [self.inner.read_channels_v() for _ in range(self.samples)]
        v = combine_samples_v(burst, self.method)
        self.last_read_s = time.perf_counter() - started
        return (v[0], v[1], v[2], v[3])

    def write_outputs_v(self, volts: Sequence[float]) -> None:
        self.inner.write_outputs_v(volts)
