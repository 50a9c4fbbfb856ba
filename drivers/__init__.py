"""The hardware boundary: one interface (base.Driver), one module per driver."""

from .base import Driver, DriverError

__all__ = ["Driver", "DriverError"]
