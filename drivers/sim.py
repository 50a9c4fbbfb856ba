"""The simulated plant behind the Driver interface (in the spirit of pyvisa-sim).

A program cannot tell this DAQ from a real one except by its name: it reads
shunt volts quantised by an ADC and takes pump drive volts. Behind it, eq. (1)
of ``qtsd.plant.physics`` runs with the scenario's *true* plant, and the scenario's
events (valves, leaks, sensor and pump faults, DAQ errors) take effect at
their times.

The hardware (transmitter, ADC, pump) is modelled here in a few lines of its
own rather than through qtsd.plant.signals: this is the physical world, signals is
the controller's calibration of it. Both use the same config numbers, so a
dry run is calibrated perfectly.

The driver never reads a clock: ``clock()`` is the loop's time (virtual in a
dry run, monotonic in real time), and the plant is advanced to it before
every read or write. In `qtsd run --speed` above 1 that clock is paced
(qtsd.runtime.clock): it never runs past the loop's next cycle, so a loop that
loses the CPU finds the plant where it left it, at most one period on.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Annotated, Callable, Literal, Sequence

import numpy as np
from pydantic import Field, model_validator

from qtsd.plant.physics import TankParameters, integrate, merge_levels
from qtsd.section import BaseDriverSection, Volts

from .base import Driver, DriverError

# The configuration (qtsd.config.Config) and the scenario (qtsd.scenario.Scenario) this driver is given sit
# above drivers/ in the layers (docs/developer/layers.md): the configuration builds its [driver] union from
# this module's section. So neither is imported here, not even for annotations: the driver reads their
# fields, and tells the scenario's events apart by ``kind``, the key each event has in the scenario file.
_STEPS = ("outlet_area", "leak")  # the events that change the water's physics, applied once at their time


class SimDriverSection(BaseDriverSection):
    """The simulated DAQ (kind = "sim")."""

    kind: Literal["sim"] = "sim"
    # ADC of the simulated DAQ (the USB-4716: 16 bit over 0-5 V at the gain used).
    adc_bits: Annotated[int, Field(ge=8, le=24)] = 16
    adc_range_v: Annotated[list[Volts], Field(min_length=2, max_length=2)] = [0.0, 5.0]

    @model_validator(mode="after")
    def _range_ordered(self):
        if self.adc_range_v[0] >= self.adc_range_v[1]:
            raise ValueError(f"adc_range_v = [low, high] needs low < high, got {self.adc_range_v}")
        return self

# A real NE43 transmitter saturates here instead of following the level.
TRANSMITTER_MIN_A = 3.8e-3
TRANSMITTER_MAX_A = 20.5e-3


@dataclass
class SimulatedPlant:
    """The true tanks: parameters, levels, extra leak holes and pump flows (SI)."""

    params: TankParameters
    levels_m: tuple[float, float, float, float]
    leak_areas_m2: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)
    flows_m3s: tuple[float, float] = (0.0, 0.0)

    @classmethod
    def from_scenario(cls, scenario, config) -> "SimulatedPlant":
        """The controller's geometry with the scenario's true split ratios and holes."""
        truth = scenario.plant
        params = config.model.tanks().with_changes(
            gamma_a=truth.gamma_a, gamma_b=truth.gamma_b, outlet_areas_m2=tuple(truth.outlet_areas_m2),
            walls_removed=(truth.wall_removed_t1_t2, truth.wall_removed_t3_t4),
        )
        # Water above the top would already have overflowed.
        levels = tuple(min(float(h), params.tank_height_m) for h in truth.initial_levels_m)
        return cls(params=params, levels_m=merge_levels(levels, params))

    def advance(self, duration_s: float) -> None:
        if duration_s > 0.0:
            self.levels_m = integrate(self.levels_m, self.flows_m3s, self.params, duration_s, self.leak_areas_m2)


def _active(event, t_s: float) -> bool:
    return event.at_s <= t_s < event.at_s + event.duration_s


class SimDriver(Driver):
    """Simulated DAQ: four shunt-voltage inputs, two pump-drive outputs."""

    name = "sim"
    # One code of the simulated ADC (range / 2^bits), set at init: a plain attribute in place of
    # Driver's property, since the loop reads it every cycle.
    input_resolution_v: float | None = None

    def __init__(self, scenario, config, clock: Callable[[], float]):
        scenario.check_fits(config)  # a level above the tank top or a hole wider than the tank
        self._clock = clock
        self._sensors = config.sensors
        self._level_lo_m = tuple(config.sensors.level_at_4ma_m)
        self._level_hi_m = tuple(config.sensors.level_at_20ma_m)
        self._pumps = config.pumps
        truth = scenario.plant
        self._pump_k_m3s = tuple(truth.pump_flow_per_volt_m3s or config.pumps.flow_per_volt_m3s)
        self._pump_v0_v = tuple(truth.pump_zero_flow_voltage_v or config.pumps.zero_flow_voltage_v)
        self.plant = SimulatedPlant.from_scenario(scenario, config)
        self._t_s = 0.0
        self._open = False
        self._noise_std_m = scenario.plant.sensor_noise_std_m
        self._rng = np.random.default_rng(scenario.seed)
        self._noise: list[float] = []  # drawn in blocks: one numpy call per 256 reads, same stream
        # A configuration of a hardware driver (a lab's own file, rehearsed in a dry run) has no
        # simulated ADC: the sim section's defaults (the USB-4716's 16 bits over 0-5 V) stand in.
        adc = config.driver if config.driver.kind == "sim" else SimDriverSection()
        lo_v, hi_v = adc.adc_range_v
        self._adc_lo_v = lo_v
        self._adc_step_v = (hi_v - lo_v) / 2 ** adc.adc_bits
        self._adc_max_code = 2 ** adc.adc_bits - 1
        self.input_resolution_v = self._adc_step_v  # Driver.input_resolution_v: the stuck check's step
        # A DAQ powers up with its outputs at 0 V.
        self._commanded_v = (0.0, 0.0)

        events = sorted(scenario.event, key=lambda e: e.at_s)
        self._steps = [e for e in events if e.kind in _STEPS]
        self._next_step = 0
        self._pump_fails = [e for e in events if e.kind == "pump_fail"]
        self._daq_errors = [e for e in events if e.kind == "daq_error"]
        self._opens = [e for e in events if e.kind == "sensor_open"]
        self._stucks = [e for e in events if e.kind == "sensor_stuck"]
        self._biases = [e for e in events if e.kind == "sensor_bias"]
        # The integration is split wherever the flows or the holes change.
        breaks = {e.at_s for e in self._steps}
        breaks |= {t for e in self._pump_fails for t in (e.at_s, e.at_s + e.duration_s)}
        self._breaks = sorted(breaks)
        self._next_break = 0
        self._n_breaks = len(self._breaks)
        self._last_current_a = [self._transmitter_a(i, h) for i, h in enumerate(self.plant.levels_m)]
        # No sensor event in the scenario (most runs): a read is the levels -> mA -> ADC chain alone, in one
        # pass (_read_plain); each channel's span hi - lo once, the same float the chain subtracts each read.
        self._plain_read = not (self._biases or self._stucks or self._opens)
        self._span_m = tuple(hi - lo for lo, hi in zip(self._level_lo_m, self._level_hi_m))

    # -- Driver interface -------------------------------------------------

    def open(self) -> None:
        self._open = True

    def close(self) -> None:
        self._open = False

    def read_channels_v(self) -> tuple[float, float, float, float]:
        if not self._open:
            self._require_open("read")
        t = self._advance_to_clock()
        for e in self._daq_errors:
            if _active(e, t):
                raise DriverError(
                    f"sim: DAQ read failed (injected daq_error until t={e.at_s + e.duration_s:g} s)"
                )
        if self._plain_read:
            return self._read_plain()
        levels = list(self.plant.levels_m)
        for e in self._biases:
            if e.at_s <= t:
                levels[e.channel - 1] += e.bias_m
        if self._noise_std_m > 0.0:
            if not self._noise:
                self._noise = self._rng.standard_normal(1024).tolist()[::-1]
            levels = [h + self._noise_std_m * self._noise.pop() for h in levels]
        # _transmitter_a written out, its clamp as comparisons (NaN and ties alike): 12 calls a read otherwise
        currents = [TRANSMITTER_MIN_A if i < TRANSMITTER_MIN_A else TRANSMITTER_MAX_A if i > TRANSMITTER_MAX_A else i
                    for i in [4.0e-3 + 16.0e-3 * (h - lo) / (hi - lo)
                              for h, lo, hi in zip(levels, self._level_lo_m, self._level_hi_m)]]
        for e in self._stucks:
            if _active(e, t):
                currents[e.channel - 1] = self._last_current_a[e.channel - 1]
        self._last_current_a = currents
        if self._opens:
            currents = list(currents)
            for e in self._opens:
                if _active(e, t):
                    currents[e.channel - 1] = 0.0
        # The shunt and the ADC (_adc_v) written out: four method calls a read otherwise.
        r, lo_v, step_v, top_code = self._sensors.shunt_resistance_ohm, self._adc_lo_v, self._adc_step_v, self._adc_max_code
        v = []
        for i in currents:
            code = round((i * r - lo_v) / step_v)
            v.append(lo_v + (0 if code < 0 else (top_code if code > top_code else code)) * step_v)
        return (v[0], v[1], v[2], v[3])

    def _read_plain(self) -> tuple[float, float, float, float]:
        """read_channels_v's chain when the scenario has no sensor event: the noise, the transmitter (its
        clamp as comparisons), the shunt and the ADC, written out for the four channels in one pass. The same
        expressions in the same order (the noise drawn h1 first), so the same volts to the bit; a read
        otherwise makes two list comprehensions and a loop of appends, a third of its cost."""
        h1, h2, h3, h4 = self.plant.levels_m
        std = self._noise_std_m
        if std > 0.0:
            if not self._noise:
                self._noise = self._rng.standard_normal(1024).tolist()[::-1]
            pop = self._noise.pop
            h1, h2, h3, h4 = h1 + std * pop(), h2 + std * pop(), h3 + std * pop(), h4 + std * pop()
        (lo1, lo2, lo3, lo4), (s1, s2, s3, s4) = self._level_lo_m, self._span_m
        i_min, i_max = TRANSMITTER_MIN_A, TRANSMITTER_MAX_A
        i1, i2 = 4.0e-3 + 16.0e-3 * (h1 - lo1) / s1, 4.0e-3 + 16.0e-3 * (h2 - lo2) / s2
        i3, i4 = 4.0e-3 + 16.0e-3 * (h3 - lo3) / s3, 4.0e-3 + 16.0e-3 * (h4 - lo4) / s4
        i1 = i_min if i1 < i_min else i_max if i1 > i_max else i1
        i2 = i_min if i2 < i_min else i_max if i2 > i_max else i2
        i3 = i_min if i3 < i_min else i_max if i3 > i_max else i3
        i4 = i_min if i4 < i_min else i_max if i4 > i_max else i4
        self._last_current_a = [i1, i2, i3, i4]
        r, lo_v, step_v, top = self._sensors.shunt_resistance_ohm, self._adc_lo_v, self._adc_step_v, self._adc_max_code
        c1, c2 = round((i1 * r - lo_v) / step_v), round((i2 * r - lo_v) / step_v)
        c3, c4 = round((i3 * r - lo_v) / step_v), round((i4 * r - lo_v) / step_v)
        return (lo_v + (0 if c1 < 0 else (top if c1 > top else c1)) * step_v,
                lo_v + (0 if c2 < 0 else (top if c2 > top else c2)) * step_v,
                lo_v + (0 if c3 < 0 else (top if c3 > top else c3)) * step_v,
                lo_v + (0 if c4 < 0 else (top if c4 > top else c4)) * step_v)

    def write_outputs_v(self, volts: Sequence[float]) -> None:
        if not self._open:
            self._require_open("write")
        if len(volts) != 2:
            raise ValueError(f"sim: expected 2 output voltages, got {len(volts)}")
        volts = (float(volts[0]), float(volts[1]))
        if not (-math.inf < volts[0] < math.inf and -math.inf < volts[1] < math.inf):  # NaN compares False
            raise DriverError(f"sim: refused to write non-finite output voltages {volts}")
        t = self._advance_to_clock()
        self._commanded_v = volts
        self._set_flows(t)

    # -- for the log ------------------------------------------------------

    def plant_state(self) -> dict:
        """The true plant now, for the log topic /qtsd/sim/plant."""
        t = self._advance_to_clock()
        return {"t_s": t, "levels_m": list(self.plant.levels_m), "flow_m3s": list(self.plant.flows_m3s)}

    plant_truth = plant_state  # the Driver interface: the loop logs the truth without sniffing for this driver

    # -- the physical world -----------------------------------------------

    def _require_open(self, what: str) -> None:
        if not self._open:
            raise DriverError(f"sim: cannot {what}: the device is not open")

    def _advance_to_clock(self) -> float:
        t = float(self._clock())
        if t < self._t_s:
            raise DriverError(f"sim: clock went backwards from t={self._t_s:g} s to t={t:g} s")
        while self._next_break < self._n_breaks and self._breaks[self._next_break] <= t:
            tb = self._breaks[self._next_break]
            self.plant.advance(tb - self._t_s)
            self._t_s = tb
            self._apply_steps(tb)
            self._set_flows(tb)
            self._next_break += 1
        if t > self._t_s:  # the loop asks three times a cycle at one time: advance only once
            self.plant.advance(t - self._t_s)
            self._t_s = t
        return t

    def _apply_steps(self, t_s: float) -> None:
        while self._next_step < len(self._steps) and self._steps[self._next_step].at_s <= t_s:
            e = self._steps[self._next_step]
            i = e.tank - 1
            if e.kind == "outlet_area":
                areas = list(self.plant.params.outlet_areas_m2)
                areas[i] = e.area_m2
                self.plant.params = self.plant.params.with_changes(outlet_areas_m2=tuple(areas))
            else:
                leaks = list(self.plant.leak_areas_m2)
                leaks[i] += e.area_m2
                self.plant.leak_areas_m2 = tuple(leaks)
            self._next_step += 1

    def _set_flows(self, t_s: float) -> None:
        p = self._pumps
        flows = []
        for j, v in enumerate(self._commanded_v):
            lo, hi = p.output_min_v, p.output_max_v  # what the output stage can drive: min(max(v, lo), hi)
            v = lo if v < lo else hi if v > hi else v
            k, v0 = self._pump_k_m3s[j], self._pump_v0_v[j]  # the real pump, not the calibration
            q = k * (v - v0) if v > v0 else 0.0
            if self._pump_fails and any(e.pump == j + 1 and _active(e, t_s) for e in self._pump_fails):
                q = 0.0
            flows.append(q)
        self.plant.flows_m3s = (flows[0], flows[1])

    def _transmitter_a(self, channel: int, level_m: float) -> float:
        lo = self._level_lo_m[channel]
        hi = self._level_hi_m[channel]
        i = 4.0e-3 + 16.0e-3 * (level_m - lo) / (hi - lo)
        return min(max(i, TRANSMITTER_MIN_A), TRANSMITTER_MAX_A)


def build(config, scenario=None, clock: Callable[[], float] | None = None) -> SimDriver:
    """The registry's factory (drivers.make_driver): the simulated DAQ on ``scenario``'s plant at ``clock``'s time."""
    missing = [name for name, given in (("scenario", scenario), ("clock", clock)) if given is None]
    if missing:
        raise ValueError(f"driver.kind = 'sim': the simulated DAQ needs the loaded scenario and the loop's clock "
                         f"(make_driver(config, scenario, clock)); not given: {', '.join(missing)}")
    return SimDriver(scenario, config, clock)
