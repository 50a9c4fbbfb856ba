"""Signal conversion between the DAQ's volts and the controller's levels and flows.

Pure functions, no I/O and no clock; every driver (sim, USB-4716, Comedi,
ADAM) hands its volts to these, so they take the calibrations, not a driver:
the configuration's [sensors] and [pumps] sections (qtsd.config), as read
here through the two Protocols below (the plant is below the configuration
in the layers, docs/developer/layers.md).

Level channels: voltage across the shunt -> loop current -> NAMUR NE43
status -> level through the two-point calibration of each transmitter.
Pump outputs: flow -> drive voltage and back through the pump's dead zone,
linear or through a measured monotone table. A stopped pump is driven at
0 V (STOP_V), not at its zero-flow voltage: see volts_for_flow.

Plain Python floats throughout: for 4 values they are about ten times
faster than numpy (measured: 1.7 us against 17 us per conversion), and
these run every cycle of a dry run that must go thousands of times faster
than real time.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol, Sequence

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


class SensorsSection(Protocol):
    """The level transmitters' calibration, as [sensors] of the configuration gives it."""

    @property
    def shunt_resistance_ohm(self) -> float:
        """The shunt each 4-20 mA loop is read across, ohm."""

    @property
    def level_at_4ma_m(self) -> Sequence[float]:
        """Per channel, the level at 4 mA, m."""

    @property
    def level_at_20ma_m(self) -> Sequence[float]:
        """Per channel, the level at 20 mA, m."""

    @property
    def level_polynomial_ma_to_m(self) -> Sequence[Sequence[float]]:
        """Per channel, a calibration polynomial from mA to m (empty: the 4/20 mA line)."""



class PumpsSection(Protocol):
    """The pumps' drive calibration and the output range, as [pumps] of the configuration gives it."""

    @property
    def zero_flow_voltage_v(self) -> Sequence[float]:
        """Per pump, the drive voltage below which it delivers nothing, V."""

    @property
    def flow_per_volt_m3s(self) -> Sequence[float]:
        """Per pump, the flow per volt above the dead zone, m^3/s per V."""

    @property
    def output_min_v(self) -> float:
        """The lowest output voltage, V."""

    @property
    def output_max_v(self) -> float:
        """The highest output voltage, V."""

    @property
    def flow_table_v(self) -> Sequence[Sequence[float]]:
        """Per pump, a measured flow table's voltages (empty: the linear law), V."""

    @property
    def flow_table_m3s(self) -> Sequence[Sequence[float]]:
        """Per pump, the flow table's flows, m^3/s."""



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


def level_from_polynomial_m(current_a: float, coeffs_ma_to_m: Sequence[float]) -> float:
    """Level of one channel through a fitted polynomial in the loop current in mA; NaN for a failed sensor.

    An out-of-range current is clamped to the NE43 measuring limits, as in
    the two-point calibration (the polynomial is validated increasing there).
    """
    status = classify_current(current_a)
    if status == FAILED:
        return math.nan
    current_ma = 1e3 * min(max(current_a, NE43_MEASURE_MIN_A), NE43_MEASURE_MAX_A)
    level = 0.0
    for c in reversed(coeffs_ma_to_m):  # Horner
        level = level * current_ma + c
    return level


@dataclass(frozen=True)
class ChannelReading:
    """One cycle's four level channels, in channel order h1..h4."""

    currents_a: tuple[float, ...]  # four, as the three below
    status: tuple[str, ...]
    levels_m: tuple[float, ...]  # NaN where the sensor failed

    @property
    def usable(self) -> tuple[bool, ...]:
        """Channels whose level may be used as a measurement (not failed, finite)."""
        return tuple(s != FAILED and math.isfinite(h) for s, h in zip(self.status, self.levels_m))


def convert_channels(volts: Sequence[float], sensors: SensorsSection) -> ChannelReading:
    """The four shunt voltages of one read as currents, NE43 status and levels.

    The same arithmetic as shunt_currents_a, classify_current and level_from_current_m, written out
    in one loop: it runs every cycle, and the three helpers cost some 25 calls a read (issue 21).
    """
    if len(volts) != 4:
        raise ValueError(f"expected 4 channel voltages, got {len(volts)}")
    r = sensors.shunt_resistance_ohm
    p1, p2, p3, p4 = sensors.level_polynomial_ma_to_m
    if not (p1 or p2 or p3 or p4):
        i1, i2, i3, i4 = float(volts[0]) / r, float(volts[1]) / r, float(volts[2]) / r, float(volts[3]) / r
        lo, hi = NE43_MEASURE_MIN_A, NE43_MEASURE_MAX_A
        if lo <= i1 <= hi and lo <= i2 <= hi and lo <= i3 <= hi and lo <= i4 <= hi:  # every channel OK
            return _every_channel_ok((i1, i2, i3, i4), sensors.level_at_4ma_m, sensors.level_at_20ma_m)
    currents, status, levels = [], [], []
    for v, lo, hi, poly in zip(volts, sensors.level_at_4ma_m, sensors.level_at_20ma_m,
                               sensors.level_polynomial_ma_to_m):
        i = float(v) / r
        if NE43_MEASURE_MIN_A <= i <= NE43_MEASURE_MAX_A:  # False for NaN: classified below
            s = OK
        else:
            s = classify_current(i)
        currents.append(i)
        status.append(s)
        if poly:
            levels.append(level_from_polynomial_m(i, poly))
        elif s == FAILED:
            levels.append(math.nan)
        else:
            if s == OUT_OF_RANGE:
                i = min(max(i, NE43_MEASURE_MIN_A), NE43_MEASURE_MAX_A)
            levels.append(lo + (i - LOOP_ZERO_A) / LOOP_SPAN_A * (hi - lo))
    return ChannelReading(tuple(currents), tuple(status), tuple(levels))


_ALL_OK = (OK, OK, OK, OK)


def _every_channel_ok(currents_a: tuple[float, float, float, float], lo_m, hi_m) -> ChannelReading:
    """convert_channels when every current is within the measuring range and every channel has the two-point
    calibration (most reads): the loop's expression for each level, written out, and the reading made
    without the frozen dataclass's __init__ (three object.__setattr__ calls): the same fields, the same floats."""
    i1, i2, i3, i4 = currents_a
    lo1, lo2, lo3, lo4 = lo_m
    hi1, hi2, hi3, hi4 = hi_m
    made = object.__new__(ChannelReading)
    made.__dict__.update(currents_a=currents_a, status=_ALL_OK,
                         levels_m=(lo1 + (i1 - LOOP_ZERO_A) / LOOP_SPAN_A * (hi1 - lo1),
                                   lo2 + (i2 - LOOP_ZERO_A) / LOOP_SPAN_A * (hi2 - lo2),
                                   lo3 + (i3 - LOOP_ZERO_A) / LOOP_SPAN_A * (hi3 - lo3),
                                   lo4 + (i4 - LOOP_ZERO_A) / LOOP_SPAN_A * (hi4 - lo4)))
    return made


def combine_samples_v(samples: Sequence[Sequence[float]], method: str) -> tuple[float, ...]:
    """One value per channel from several reads of all channels (oversampling): ``mean`` or ``median``.

    A NaN in any sample of a channel makes that channel NaN: a wire that
    drops out during the burst is a fault, not something to average away.
    """
    out = []
    for channel in zip(*samples):
        values = sorted(float(v) for v in channel)
        if not all(math.isfinite(v) for v in values):
            out.append(math.nan)
        elif method == "mean":
            out.append(math.fsum(values) / len(values))
        elif method == "median":
            n = len(values)
            out.append(values[n // 2] if n % 2 else 0.5 * (values[n // 2 - 1] + values[n // 2]))
        else:
            raise ValueError(f"unknown oversampling filter {method!r}; use mean or median")
    return tuple(out)


def _interpolate(x: float, xs: Sequence[float], ys: Sequence[float]) -> float:
    """Piecewise-linear y(x) through the points, held at the end values outside them."""
    if x <= xs[0]:
        return ys[0]
    for x0, x1, y0, y1 in zip(xs, xs[1:], ys, ys[1:]):
        if x <= x1:
            return y0 + (y1 - y0) * (x - x0) / (x1 - x0)
    return ys[-1]


# The drive of a stopped pump: no drive at all. Within the output range (a DAQ whose range starts
# above 0 V stops the pump at its lowest output; one that goes negative still gets 0 V, not -10 V).
STOP_V = 0.0


def _table_volts(q: float, table_v: Sequence[float], table_q: Sequence[float]) -> float:
    """The drive voltage of a measured pump table for flow q > 0."""
    running = [k for k, f in enumerate(table_q) if f > 0.0]
    first = max(running[0] - 1, 0)  # interpolate from the last zero-flow point up
    return _interpolate(q, table_q[first:], table_v[first:])


def volts_for_flow(flows_m3s: Sequence[float], pumps: PumpsSection) -> tuple[float, float]:
    """Drive voltages (pump A, pump B) that ask for ``flows_m3s``, within the output range.

    A flow of 0, or one that is negative or not finite, stops the pump: its output gets 0 V
    (STOP_V, clamped to the output range), an output never receives NaN, and a broken controller
    never gets full power. Not the zero-flow voltage V0: V0 is an estimate of where the dead zone
    ends, and a pump whose real dead zone ends lower delivers water at V0 (0.45 V against a
    configured 0.5 V fed T1 and T4 through every "stopped" stretch of an identification experiment
    and biased every fit; a trip that "stops" a pump at V0 would keep filling the tank it guards).
    Every zero-flow command follows this rule, not only the safe state: 0 m^3/s means stopped
    wherever it comes from (an operator's manual 0, a trip, the safe state), and one rule here
    keeps them from disagreeing. A flow above 0 is driven through the calibration as before.
    """
    if len(flows_m3s) != 2:
        raise ValueError(f"expected 2 pump flows, got {len(flows_m3s)}")
    lo, hi = pumps.output_min_v, pumps.output_max_v
    out = []
    for q, v0, k, tv, tq in zip(flows_m3s, pumps.zero_flow_voltage_v, pumps.flow_per_volt_m3s,
                                pumps.flow_table_v, pumps.flow_table_m3s):
        q = float(q)
        if not 0.0 < q < math.inf:  # not finite and positive (NaN compares False): stopped
            v = STOP_V
        elif tv:
            v = _table_volts(q, tv, tq)
        else:
            v = v0 + q / k
        # min(max(v, lo), hi) as comparisons, NaN and ties alike: four builtin calls a cycle fewer
        out.append(lo if v < lo else hi if v > hi else v)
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
    for v, v0, k, tv, tq in zip(volts, pumps.zero_flow_voltage_v, pumps.flow_per_volt_m3s,
                                pumps.flow_table_v, pumps.flow_table_m3s):
        v = float(v)
        if not -math.inf < v < math.inf:  # NaN compares False
            out.append(math.nan)
            continue
        v = lo if v < lo else hi if v > hi else v  # min(max(v, lo), hi), as in volts_for_flow
        if tv:
            out.append(_interpolate(v, tv, tq))
        else:
            out.append(k * (v - v0) if v > v0 else 0.0)
    return (out[0], out[1])
