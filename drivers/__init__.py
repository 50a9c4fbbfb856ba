"""The hardware boundary: one interface (base.Driver), one module per driver, a factory by `kind`."""

from __future__ import annotations

from .base import Driver, DriverError

__all__ = ["Driver", "DriverError", "make_driver", "HARDWARE_KINDS"]

HARDWARE_KINDS = ("daqnavi", "comedi", "adam")


def make_driver(config) -> Driver:
    """The (not yet opened) hardware driver that ``config.driver`` names.

    It comes wrapped in ``drivers.oversampling.Oversampled``: N reads per
    cycle if configured, and always ``last_read_s`` / ``last_write_s``, the
    wall time of the last read and write.

    The simulated DAQ is not built here: it needs a scenario and the loop's
    clock, which only the caller has (``drivers.sim.SimDriver(scenario, config, clock)``).
    """
    from qtsd.errors import ConfigError

    section = config.driver
    if section.kind == "sim":
        raise ConfigError("driver.kind = 'sim': the simulated DAQ is built by the caller with a scenario "
                          "and a clock (drivers.sim.SimDriver), not by make_driver")
    if section.kind == "daqnavi":
        from .daqnavi import DaqNaviDriver

        driver = DaqNaviDriver(section)
    elif section.kind == "comedi":
        from .comedi import ComediDriver

        driver = ComediDriver(section, (config.pumps.output_min_v, config.pumps.output_max_v))
    elif section.kind == "adam":
        from .adam import AdamDriver

        driver = AdamDriver(section, config.sensors.shunt_resistance_ohm)
    else:  # the config's union refuses any other kind; this is a programming error
        raise ConfigError(f"driver.kind = {section.kind!r}: no such driver")
    from .oversampling import Oversampled

    return Oversampled(driver, section.oversampling, section.oversampling_filter)
