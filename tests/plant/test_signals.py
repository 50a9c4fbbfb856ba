"""qtsd.plant.signals: shunt volts -> NE43 status and levels; pump flows <-> drive volts.

Expected values are worked out by hand from the rig's defaults: 220 ohm
shunt, 4 mA = 0 m and 20 mA = 0.25 m, pump flow 4e-6 m^3/s per volt above
a 0.5 V dead zone, outputs 0-5 V.
"""

import math
import random

import pytest

from qtsd.config import PumpsSection, SensorsSection
from qtsd.plant.signals import (
    FAILED,
    ChannelReading,
    OK,
    OUT_OF_RANGE,
    classify_current,
    convert_channels,
    flow_for_volts,
    level_from_current_m,
    level_from_polynomial_m,
    shunt_currents_a,
    volts_for_flow,
)

SENSORS = SensorsSection()
PUMPS = PumpsSection()


def test_mid_span_current_reads_mid_span_level():
    # 12 mA * 220 ohm = 2.64 V; 12 mA is half-way from 4 to 20 mA -> 0.125 m.
    r = convert_channels([2.64, 2.64, 2.64, 2.64], SENSORS)
    assert r.currents_a == pytest.approx([12e-3] * 4, rel=1e-12)
    assert r.status == (OK, OK, OK, OK)
    assert r.levels_m == pytest.approx([0.125] * 4, abs=1e-12)
    assert r.usable == (True, True, True, True)


def test_calibration_end_points_and_per_channel_calibration():
    # 4 mA -> 0.88 V, 20 mA -> 4.40 V. Channel 1 calibrated 0.01..0.21 m:
    # 12 mA is its mid-span, 0.11 m.
    sensors = SensorsSection(level_at_4ma_m=[0.01, 0.0, 0.0, 0.0], level_at_20ma_m=[0.21, 0.25, 0.25, 0.25])
    r = convert_channels([2.64, 0.88, 4.40, 1.76], sensors)
    # 1.76 V = 8 mA: a quarter of the span, 0.0625 m.
    assert r.levels_m == pytest.approx([0.11, 0.0, 0.25, 0.0625], abs=1e-12)


def test_shunt_current_is_volts_over_ohms():
    assert shunt_currents_a([1.0, 2.2, 0.0, 4.4], 220.0) == pytest.approx([1 / 220, 0.01, 0.0, 0.02], rel=1e-12)


@pytest.mark.parametrize(
    "milliamps, status",
    [
        (0.0, FAILED),
        (3.59, FAILED),
        (3.6, OUT_OF_RANGE),
        (3.79, OUT_OF_RANGE),
        (3.8, OK),
        (12.0, OK),
        (20.5, OK),
        (20.51, OUT_OF_RANGE),
        (21.0, OUT_OF_RANGE),
        (21.01, FAILED),
        (float("nan"), FAILED),
        (float("inf"), FAILED),
        (-5.0, FAILED),
    ],
)
def test_namur_ne43_boundaries(milliamps, status):
    assert classify_current(milliamps * 1e-3) == status


def test_open_wire_and_nan_are_failed_nan_levels_and_masked():
    # 0 V: no loop current at all (broken wire); NaN: the ADC gave nothing.
    r = convert_channels([0.0, float("nan"), 2.64, 0.5], SENSORS)
    assert r.status == (FAILED, FAILED, OK, FAILED)  # 0.5 V = 2.27 mA
    assert math.isnan(r.levels_m[0]) and math.isnan(r.levels_m[1]) and math.isnan(r.levels_m[3])
    assert r.levels_m[2] == pytest.approx(0.125)
    assert r.usable == (False, False, True, False)


def test_out_of_range_is_usable_and_clamped_where_the_transmitter_saturates():
    # 3.7 mA and 20.8 mA are beyond the NE43 measuring range: the level is that
    # of 3.8 mA, (3.8-4)/16 * 0.25 = -0.003125 m, and of 20.5 mA,
    # 16.5/16 * 0.25 = 0.2578125 m.
    volts = [3.7e-3 * 220, 20.8e-3 * 220, 3.8e-3 * 220, 20.5e-3 * 220]
    r = convert_channels(volts, SENSORS)
    assert r.status[:2] == (OUT_OF_RANGE, OUT_OF_RANGE)
    assert r.levels_m == pytest.approx([-0.003125, 0.2578125, -0.003125, 0.2578125], abs=1e-9)
    assert r.usable == (True, True, True, True)


def _same(a, b) -> bool:
    return all(x == y or (x != x and y != y) for x, y in zip(a, b, strict=True))


@pytest.mark.parametrize("poly", [[], [-0.0625, 0.015625]])  # the 4/20 mA line; the same line as a polynomial
def test_the_conversion_of_a_read_is_the_helpers_digit_for_digit(poly):
    # issue 21: convert_channels writes shunt_currents_a, classify_current and level_from_current_m out in one
    # loop; every NE43 boundary (3.6, 3.8, 20.5, 21 mA: NAMUR NE43 via the module's constants), each side of
    # them, NaN, the infinities and a negative voltage must give the very same floats and status.
    r = SENSORS.shunt_resistance_ohm
    edges_ma = [3.6, 3.8, 20.5, 21.0]
    currents_a = [e * 1e-3 + d for e in edges_ma for d in (-1e-9, 0.0, 1e-9)] + [12e-3, 4e-3, 20e-3, 0.0, -1e-3]
    volts = [i * r for i in currents_a] + [math.nan, math.inf, -math.inf, 2.64]
    sensors = SENSORS.model_copy(update={"level_polynomial_ma_to_m": [poly] * 4})
    for k in range(0, len(volts), 4):
        read = (volts + volts[:4])[k:k + 4]
        got = convert_channels(read, sensors)
        currents = shunt_currents_a(read, r)
        levels = [level_from_polynomial_m(i, poly) if poly else level_from_current_m(i, lo, hi)
                  for i, lo, hi in zip(currents, sensors.level_at_4ma_m, sensors.level_at_20ma_m)]
        assert _same(got.currents_a, currents)
        assert got.status == tuple(classify_current(i) for i in currents)
        assert _same(got.levels_m, levels), (read, got.levels_m, levels)


def test_a_read_with_every_channel_in_range_is_the_helpers_digit_for_digit():
    # convert_channels writes the read with four OK channels out on its own: random currents across the
    # measuring range, its two ends (3.8 and 20.5 mA, NAMUR NE43) and the step just outside them (the general
    # path), through a calibration of its own for each channel, must give the helpers' floats, the OK status
    # and a reading equal to one the dataclass's own constructor makes.
    rng = random.Random(7)
    sensors = SENSORS.model_copy(update={"level_at_4ma_m": [0.0, 0.01, -0.002, 0.005],
                                         "level_at_20ma_m": [0.25, 0.24, 0.3, 0.251]})
    r = sensors.shunt_resistance_ohm
    edges = [3.8e-3, 20.5e-3, 3.8e-3 - 1e-12, 20.5e-3 + 1e-12]
    for _ in range(2000):
        currents_a = [rng.choice(edges) if rng.random() < 0.1 else rng.uniform(3.8e-3, 20.5e-3) for _ in range(4)]
        read = [i * r for i in currents_a]
        got = convert_channels(read, sensors)
        currents = shunt_currents_a(read, r)
        status = tuple(classify_current(i) for i in currents)
        levels = tuple(level_from_current_m(i, lo, hi)
                       for i, lo, hi in zip(currents, sensors.level_at_4ma_m, sensors.level_at_20ma_m))
        assert got == ChannelReading(currents, status, levels), (read, got)
        assert repr(got) == repr(ChannelReading(currents, status, levels))


def test_wrong_channel_count_is_refused():
    with pytest.raises(ValueError):
        convert_channels([2.64, 2.64, 2.64], SENSORS)


def test_flow_to_volts_and_back():
    # V = 0.5 + q / 4e-6: 8e-6 m^3/s -> 2.5 V, 2e-6 -> 1.0 V.
    assert volts_for_flow([8e-6, 2e-6], PUMPS) == pytest.approx((2.5, 1.0), abs=1e-12)
    assert flow_for_volts([2.5, 1.0], PUMPS) == pytest.approx((8e-6, 2e-6), rel=1e-12)


def test_zero_negative_and_non_finite_flows_stop_the_pump_at_0_v_never_nan():
    # Stopped is 0 V, not the configured zero-flow voltage (0.5 V): a pump whose real dead zone
    # ends at 0.45 V delivers 4e-6 * 0.05 = 2e-7 m^3/s at 0.5 V (issue 22).
    for bad in (0.0, -1e-6, float("nan"), float("inf"), float("-inf")):
        volts = volts_for_flow([bad, bad], PUMPS)
        assert volts == (0.0, 0.0)
        assert flow_for_volts(volts, PUMPS) == (0.0, 0.0)


def test_the_smallest_flow_above_zero_is_still_driven_through_the_dead_zone():
    # 1e-9 m^3/s: 0.5 + 1e-9 / 4e-6 = 0.50025 V; only a flow of 0 jumps to 0 V.
    assert volts_for_flow([1e-9, 4e-6], PUMPS) == pytest.approx((0.50025, 1.5), abs=1e-12)


def test_a_stop_is_0_v_within_an_output_range_that_spans_it():
    # A +-10 V output (OUTPUT_MIN_V of qtsd/section.py) stops the pump at 0 V, not at -10 V.
    assert volts_for_flow([0.0, float("nan")], PumpsSection(output_min_v=-10.0)) == (0.0, 0.0)


def test_flow_beyond_output_range_is_clamped_to_output_max():
    # 30e-6 m^3/s would need 0.5 + 7.5 = 8 V; the output stops at 5 V,
    # which gives 4e-6 * 4.5 = 18e-6 m^3/s.
    assert volts_for_flow([30e-6, 18e-6], PUMPS) == pytest.approx((5.0, 5.0))
    assert flow_for_volts([5.0, 7.0], PUMPS) == pytest.approx((18e-6, 18e-6), rel=1e-12)


def test_volts_in_dead_zone_give_no_flow():
    assert flow_for_volts([0.0, 0.5], PUMPS) == (0.0, 0.0)
    assert flow_for_volts([0.3, -1.0], PUMPS) == (0.0, 0.0)


def test_output_min_above_dead_zone_is_respected():
    pumps = PumpsSection(output_min_v=1.0)
    assert volts_for_flow([float("nan"), 0.0], pumps) == (1.0, 1.0)


def test_flow_of_a_non_number_voltage_is_unknown():
    q = flow_for_volts([float("nan"), 2.5], PUMPS)
    assert math.isnan(q[0]) and q[1] == pytest.approx(8e-6)
    # nor an infinite one (no DAQ drives it): unknown, not the clamped 18e-6 m^3/s at 5 V
    assert all(math.isnan(f) for f in flow_for_volts([math.inf, -math.inf], PUMPS))
