"""The one interface every DAQ driver implements.

A driver knows wires and volts: it reads the four level channels as the
voltage across each transmitter's shunt and writes the two pump outputs as
voltages. It knows nothing of levels, flows or the controller; the loop
converts with qtsd.plant.signals.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Sequence


class DriverError(Exception):
    """A read, write, open or close of the DAQ failed; the loop's safety layer handles it."""


class Driver(ABC):
    """A DAQ as the loop sees it: four shunt voltages in, two pump drive voltages out, in volts.

    Every driver registered in drivers.REGISTRY keeps this contract
    (tests/drivers/test_driver_contract.py): a failure is a DriverError whose
    message starts with ``name``, a closed driver refuses I/O, ``close`` is
    safe twice, and a driver opens again after its device comes back.
    """

    name: str = "driver"

    @property
    def input_resolution_v(self) -> float | None:
        """The smallest step of a level input, in shunt volts: one ADC code or the module's last digit.

        The safety layer's stuck-sensor check (qtsd.safety) asks whether a
        reading that repeats could have moved by less than this. A driver
        gives its own figure from its device's documentation or, where the
        board says, from the board itself; None: unknown (then any predicted
        movement counts, the stricter reading).
        """
        return None

    @abstractmethod
    def open(self) -> None:
        """Acquire the device. Raises DriverError with the device and the cause."""

    @abstractmethod
    def read_channels_v(self) -> tuple[float, float, float, float]:
        """The voltage across each of the four transmitter shunts, in channel order h1..h4."""

    @abstractmethod
    def write_outputs_v(self, volts: Sequence[float]) -> None:
        """Set the two pump drive outputs (pump A, pump B), in volts."""

    @abstractmethod
    def close(self) -> None:
        """Release the device; safe to call twice."""

    def plant_truth(self) -> dict | None:
        """The true plant state (``/qtsd/sim/plant``) where the driver has one (the simulated DAQ), else None.

        A real DAQ cannot know the truth; the loop logs it when it is there, without asking what driver it has.
        """
        return None

    def __enter__(self):
        self.open()
        return self

    def __exit__(self, *exc):
        self.close()
