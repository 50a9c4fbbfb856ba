"""Any Comedi-supported board (e.g. a PCI-1716 under adv_pci1710) through comedilib, with ctypes.

At open the driver finds the analog input and output subdevices (or takes
the configured ones), picks for each input the narrowest range that covers
0..input_max_v, and for each output the narrowest that covers the pump drive
range. Raw counts are converted here, as comedi_to_phys does with its default
out-of-range behaviour: a count of 0 or maxdata is a saturated ADC and reads
as NaN (a fault for the NE43 check, never a level).
"""

from __future__ import annotations

import ctypes
import math
import os
from typing import Annotated, Literal, Sequence

from pydantic import Field

from qtsd.section import OUTPUT_MAX_V

from .base import Driver, DriverError
from .hardware import FourChannels, HardwareDriverSection, TwoChannels
from ._native import bind, load_library


class ComediDriverSection(HardwareDriverSection):
    """Any Comedi-supported board (e.g. PCI-1716 under adv_pci1710) through comedilib."""

    kind: Literal["comedi"]
    device: Annotated[str, Field(min_length=1)] = "/dev/comedi0"
    # Subdevice numbers; -1 = the first analog input / output subdevice the board has.
    input_subdevice: Annotated[int, Field(ge=-1, le=255)] = -1
    output_subdevice: Annotated[int, Field(ge=-1, le=255)] = -1
    input_channels: FourChannels = [0, 1, 2, 3]
    output_channels: TwoChannels = [0, 1]
    # The narrowest input range that covers [0, this] volts is picked at open.
    input_max_v: Annotated[float, Field(gt=0, le=OUTPUT_MAX_V)] = 5.0
    analog_reference: Literal["ground", "common", "diff"] = "ground"
    library: Annotated[str, Field(min_length=1)] = "libcomedi.so.0"


COMEDI_SUBD_AI = 1
COMEDI_SUBD_AO = 2
AREF = {"ground": 0, "common": 1, "diff": 2}
UNIT_VOLT = 0


class ComediRange(ctypes.Structure):
    """comedilib's comedi_range (comedilib.h): a range's min, max and unit."""

    _fields_ = [("min", ctypes.c_double), ("max", ctypes.c_double), ("unit", ctypes.c_uint)]


lsampl_t = ctypes.c_uint


class ComediDriver(Driver):
    """A Comedi board (a kernel driver of comedi.org) through comedilib (libcomedi.so.0), in volts."""

    name = "comedi"

    def __init__(self, section, output_range_v: tuple[float, float]):
        """``section``: the ComediDriverSection; ``output_range_v``: the pump drive range (pumps.output_*_v)."""
        self.cfg = section
        self._output_range_v = output_range_v
        self._lib = None
        self._dev = None

    @property
    def input_resolution_v(self) -> float | None:
        """The coarsest input step of the opened board (range / maxdata, as comedi_to_phys scales); None
        before open. The safety layer's stuck-sensor check needs it."""
        inputs = getattr(self, "_inputs", None)
        if not inputs:
            return None
        return max((rng.max - rng.min) / maxdata for _, rng, maxdata in inputs)

    # -- helpers ----------------------------------------------------------

    def _load(self) -> None:
        if self._lib is not None:
            return
        lib = load_library(self.name, self.cfg.device, self.cfg.library,
                           "install comedilib (Debian package libcomedi0) or set driver.library")
        p, u, i = ctypes.c_void_p, ctypes.c_uint, ctypes.c_int
        f = {}
        for name, res, args in [
            ("comedi_open", p, [ctypes.c_char_p]),
            ("comedi_close", i, [p]),
            ("comedi_find_subdevice_by_type", i, [p, i, u]),
            ("comedi_get_subdevice_type", i, [p, u]),
            ("comedi_get_n_ranges", i, [p, u, u]),
            ("comedi_get_range", ctypes.POINTER(ComediRange), [p, u, u, u]),
            ("comedi_get_maxdata", lsampl_t, [p, u, u]),
            ("comedi_data_read", i, [p, u, u, u, u, ctypes.POINTER(lsampl_t)]),
            ("comedi_data_write", i, [p, u, u, u, u, lsampl_t]),
            ("comedi_errno", i, []),
            ("comedi_strerror", ctypes.c_char_p, [i]),
        ]:
            f[name] = bind(lib, self.name, self.cfg.library, name, res, args)
        self._f = f
        self._lib = lib

    def _error(self, what: str) -> DriverError:
        code = self._f["comedi_errno"]()
        text = (self._f["comedi_strerror"](code) or b"").decode(errors="replace")
        return DriverError(f"comedi: {self.cfg.device}: {what} failed: comedi error {code} ({text})")

    def _subdevice(self, configured: int, kind: int, label: str) -> int:
        f = self._f
        if configured >= 0:
            t = f["comedi_get_subdevice_type"](self._dev, configured)
            if t != kind:
                raise DriverError(f"comedi: {self.cfg.device}: subdevice {configured} is not an {label} "
                                  f"subdevice (type {t}); leave {label.replace(' ', '_')}_subdevice unset to find it")
            return configured
        s = f["comedi_find_subdevice_by_type"](self._dev, kind, 0)
        if s < 0:
            raise DriverError(f"comedi: {self.cfg.device}: the board has no {label} subdevice")
        return s

    def _narrowest_range(self, subdevice: int, channel: int, lo_v: float, hi_v: float, label: str):
        """(range index, range, maxdata) of the narrowest volt range covering lo_v..hi_v."""
        f = self._f
        n = f["comedi_get_n_ranges"](self._dev, subdevice, channel)
        if n < 0:
            raise self._error(f"comedi_get_n_ranges of {label} channel {channel}")
        best = None
        for k in range(n):
            r = f["comedi_get_range"](self._dev, subdevice, channel, k)
            if not r:
                raise self._error(f"comedi_get_range of {label} channel {channel}")
            r = r.contents
            if r.unit == UNIT_VOLT and r.min <= lo_v and r.max >= hi_v:
                if best is None or r.max - r.min < best[1].max - best[1].min:
                    best = (k, ComediRange(r.min, r.max, r.unit))
        if best is None:
            raise DriverError(f"comedi: {self.cfg.device}: no range of {label} channel {channel} covers "
                              f"{lo_v:g}..{hi_v:g} V")
        maxdata = f["comedi_get_maxdata"](self._dev, subdevice, channel)
        if maxdata == 0:
            raise self._error(f"comedi_get_maxdata of {label} channel {channel}")
        return best[0], best[1], maxdata

    # -- Driver interface -------------------------------------------------

    def open(self) -> None:
        self.close()
        self._load()
        dev = self._f["comedi_open"](os.fsencode(self.cfg.device))
        if not dev:
            code = self._f["comedi_errno"]()
            text = (self._f["comedi_strerror"](code) or b"").decode(errors="replace")
            raise DriverError(f"comedi: {self.cfg.device}: cannot open the device: {text} (comedi error {code})")
        self._dev = dev
        try:
            self._ai = self._subdevice(self.cfg.input_subdevice, COMEDI_SUBD_AI, "analog input")
            self._ao = self._subdevice(self.cfg.output_subdevice, COMEDI_SUBD_AO, "analog output")
            self._inputs = [self._narrowest_range(self._ai, ch, 0.0, self.cfg.input_max_v, "input")
                            for ch in self.cfg.input_channels]
            lo, hi = self._output_range_v
            self._outputs = [self._narrowest_range(self._ao, ch, lo, hi, "output")
                             for ch in self.cfg.output_channels]
        except DriverError:
            self.close()
            raise
        self._aref = AREF[self.cfg.analog_reference]
        self._sample = lsampl_t()

    def read_channels_v(self) -> tuple[float, float, float, float]:
        if self._dev is None:
            raise DriverError(f"comedi: {self.cfg.device}: cannot read: the device is not open")
        out = []
        read = self._f["comedi_data_read"]
        for ch, (rng_index, rng, maxdata) in zip(self.cfg.input_channels, self._inputs):
            if read(self._dev, self._ai, ch, rng_index, self._aref, ctypes.byref(self._sample)) < 0:
                raise self._error(f"comedi_data_read of input channel {ch}")
            code = self._sample.value
            if code == 0 or code >= maxdata:  # the ADC saturated: the true value is unknown
                out.append(math.nan)
            else:
                out.append(rng.min + (rng.max - rng.min) * code / maxdata)
        return (out[0], out[1], out[2], out[3])

    def write_outputs_v(self, volts: Sequence[float]) -> None:
        if self._dev is None:
            raise DriverError(f"comedi: {self.cfg.device}: cannot write: the device is not open")
        if len(volts) != 2:
            raise ValueError(f"comedi: expected 2 output voltages, got {len(volts)}")
        codes = []
        for v, (_, rng, maxdata) in zip(volts, self._outputs):
            v = float(v)
            if not math.isfinite(v):
                raise DriverError(f"comedi: {self.cfg.device}: refused to write a non-finite output voltage {v}")
            code = round((v - rng.min) / (rng.max - rng.min) * maxdata)
            codes.append(min(max(code, 0), maxdata))
        write = self._f["comedi_data_write"]
        for ch, (rng_index, _, _), code in zip(self.cfg.output_channels, self._outputs, codes):
            if write(self._dev, self._ao, ch, rng_index, self._aref, code) < 0:
                raise self._error(f"comedi_data_write of output channel {ch}")

    def close(self) -> None:
        if self._dev is not None:
            dev, self._dev = self._dev, None
            self._f["comedi_close"](dev)


def build(config, scenario=None, clock=None) -> ComediDriver:
    """The registry's factory (drivers.make_driver): the driver of ``config.driver``, not opened."""
    return ComediDriver(config.driver, (config.pumps.output_min_v, config.pumps.output_max_v))
