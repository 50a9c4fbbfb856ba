"""Signal conversion between the DAQ's volts and the controller's levels and flows.

Pure functions, no I/O and no clock; every driver (sim, USB-4716, Comedi,
ADAM) hands its volts to these, so they take config sections, not a driver.

Level channels: voltage across the shunt -> loop current -> NAMUR NE43
status -> level through the two-point calibration of each transmitter.
Pump outputs: flow -> drive voltage and back through the pump's dead zone.

Plain Python floats throughout: for 4 values they are about ten times
faster than numpy (measured: 1.7 us against 17 us per conversion), and
these run every cycle of a dry run that must go thousands of times faster
than real time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

from .config import PumpsSection, SensorsSection

# NAMUR NE43 status of a 4-20 mA loop current.
OK = "ok"  # 3.8-20.5 mA inclusive: a measurement
OUT_OF_RANGE = "out_of_range"  # 3.6-3.8 or 20.5-21 mA: beyond what the transmitter measures
FAILED = "failed"  # below 3.6 or above 21 mA, or not a number: a broken sensor or wire

NE43_MEASURE_MIN_A = 3.8e-3
NE43_MEASURE_MAX_A = 20.5e-3
NE43_FAIL_BELOW_A = 3.6e-3
NE43_FAIL_ABOVE_A = 21.0e-3

LOOP_ZERO_A = 4.0e-3  # current at the level_at_4ma_m calibration point
LOOP_SPAN_A = 16.0e-3  # 4 mA to 20 mA


def shunt_currents_a(volts: Sequence[float], shunt_resistance_ohm: float) -> tuple[float, ...]:
    """Loop currents from the voltages across the shunts: I = V / R."""
    return tuple(float(v) / shunt_resistance_ohm for v in volts)


def classify_current(current_a: float) -> str:
    """NE43 status (OK, OUT_OF_RANGE or FAILED) of one loop current."""
    if not math.isfinite(current_a):
        return FAILED
    if NE43_MEASURE_MIN_A <= current_a <= NE43_MEASURE_MAX_A:
        return OK
    if current_a < NE43_FAIL_BELOW_A or current_a > NE43_FAIL_ABOVE_A:
        return FAILED
    return OUT_OF_RANGE


def level_from_current_m(current_a: float, level_at_4ma_m: float, level_at_20ma_m: float) -> float:
    """Level of one channel through its two-point calibration; NaN for a failed sensor.

    An out-of-range current is clamped to the level at the NE43 measuring
    limit (3.8 or 20.5 mA) where the transmitter saturates, so the level
    stays monotonic in the current across the status boundary.
    """
    status = classify_current(current_a)
    if status == FAILED:
        return math.nan
    if status == OUT_OF_RANGE:
        current_a = min(max(current_a, NE43_MEASURE_MIN_A), NE43_MEASURE_MAX_A)
    return level_at_4ma_m + (current_a - LOOP_ZERO_A) / LOOP_SPAN_A * (level_at_20ma_m - level_at_4ma_m)


@dataclass(frozen=True)
class ChannelReading:
    """One cycle's four level channels, in channel order h1..h4."""

    currents_a: tuple[float, float, float, float]
    status: tuple[str, str, str, str]
    levels_m: tuple[float, float, float, float]  # NaN where the sensor failed

    @property
    def usable(self) -> tuple[bool, bool, bool, bool]:
        """Channels whose level may be used as a measurement (not failed, finite)."""
        return tuple(s != FAILED and math.isfinite(h) for s, h in zip(self.status, self.levels_m))


def convert_channels(volts: Sequence[float], sensors: SensorsSection) -> ChannelReading:
    """The four shunt voltages of one read as currents, NE43 status and levels."""
    if len(volts) != 4:
        raise ValueError(f"expected 4 channel voltages, got {len(volts)}")
    currents = shunt_currents_a(volts, sensors.shunt_resistance_ohm)
    status = tuple(classify_current(i) for i in currents)
    levels = tuple(
        level_from_current_m(i, lo, hi)
        for i, lo, hi in zip(currents, sensors.level_at_4ma_m, sensors.level_at_20ma_m)
    )
    return ChannelReading(currents, status, levels)


def volts_for_flow(flows_m3s: Sequence[float], pumps: PumpsSection) -> tuple[float, float]:
    """Drive voltages (pump A, pump B) that ask for ``flows_m3s``, within the output range.

    A flow that is negative or not finite stops the pump (zero-flow voltage):
    an output never receives NaN, and a broken controller never gets full power.
    """
    if len(flows_m3s) != 2:
        raise ValueError(f"expected 2 pump flows, got {len(flows_m3s)}")
    lo, hi = pumps.output_min_v, pumps.output_max_v
    out = []
    for q, v0, k in zip(flows_m3s, pumps.zero_flow_voltage_v, pumps.flow_per_volt_m3s):
        q = float(q)
        v = v0 + q / k if math.isfinite(q) and q > 0.0 else v0
        out.append(min(max(v, lo), hi))
    return (out[0], out[1])


def flow_for_volts(volts: Sequence[float], pumps: PumpsSection) -> tuple[float, float]:
    """The flows (pump A, pump B) that drive voltages give: 0 in the dead zone.

    The voltage is first clamped to the output range, as the DAQ would; a
    voltage that is not a number means no known flow (NaN), for the log.
    """
    if len(volts) != 2:
        raise ValueError(f"expected 2 pump voltages, got {len(volts)}")
    lo, hi = pumps.output_min_v, pumps.output_max_v
    out = []
    for v, v0, k in zip(volts, pumps.zero_flow_voltage_v, pumps.flow_per_volt_m3s):
        v = float(v)
        if not math.isfinite(v):
            out.append(math.nan)
            continue
        v = min(max(v, lo), hi)
        out.append(k * (v - v0) if v > v0 else 0.0)
    return (out[0], out[1])
