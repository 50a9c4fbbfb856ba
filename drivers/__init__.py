"""The hardware boundary: one interface (base.Driver), one module per driver, a registry by `kind`.

As python-can's ``can.Bus(interface=...)`` picks a backend by name, the
``kind`` of the configuration's ``[driver]`` table picks a module here. Each
module keeps beside its driver:

- its section, the pydantic model of its ``[driver]`` table, with ``kind`` a
  Literal of its name (a subclass of qtsd.section.BaseDriverSection);
- ``build(config, scenario, clock) -> Driver``, the driver not yet opened.

A new driver is one module and one line in REGISTRY (and its entry in
tests/drivers/test_driver_contract.py). qtsd.config builds its ``driver`` union from
REGISTRY, so a driver module must not import qtsd.config or qtsd.scenario, not
even inside a function (they are above drivers in the layers, docs/developer/layers.md);
qtsd.section has what a section needs, and the driver reads the configuration
and scenario it is given by their fields.
"""

from __future__ import annotations

import importlib

from .base import Driver, DriverError

__all__ = ["Driver", "DriverError", "REGISTRY", "driver_kinds", "driver_section", "make_driver"]

# kind -> (module, its section's class name). The first is the kind of a [driver] table without `kind`.
REGISTRY: dict[str, tuple[str, str]] = {
    "sim": ("drivers.sim", "SimDriverSection"),
    "daqnavi": ("drivers.daqnavi", "DaqNaviDriverSection"),
    "comedi": ("drivers.comedi", "ComediDriverSection"),
    "adam": ("drivers.adam", "AdamDriverSection"),
}


def driver_kinds() -> tuple[str, ...]:
    """Every registered kind, in the order error messages list them."""
    return tuple(REGISTRY)


def driver_section(kind: str):
    """The section class (pydantic model of the [driver] table) of ``kind``."""
    module, name = REGISTRY[kind]
    return getattr(importlib.import_module(module), name)


def make_driver(config, scenario=None, clock=None, kind: str | None = None) -> Driver:
    """The (not yet opened) driver that ``config.driver`` names, or ``kind = "sim"`` in its place.

    The simulated DAQ needs the loaded scenario (its true plant and events)
    and the loop's clock (virtual or monotonic); a hardware driver ignores
    both and comes wrapped in ``drivers.oversampling.Oversampled``: N reads
    per cycle if configured, and always ``last_read_s`` / ``last_write_s``,
    the wall time of the last read and write.

    ``kind = "sim"`` builds the simulated DAQ whatever the configuration
    names: a dry run of a lab's own hardware configuration (its ADC is then
    the sim section's default).
    """
    from .hardware import HardwareDriverSection

    section = config.driver
    kind = kind or section.kind
    if kind not in (section.kind, "sim"):
        raise ValueError(f"make_driver: kind {kind!r} needs its own [driver] table; this configuration's is "
                         f"{section.kind!r}")
    module, _ = REGISTRY[kind]  # the config's union admits registered kinds only
    driver = importlib.import_module(module).build(config, scenario, clock)
    if kind == section.kind and isinstance(section, HardwareDriverSection):
        from .oversampling import Oversampled

        driver = Oversampled(driver, section.oversampling, section.oversampling_filter)
    return driver
