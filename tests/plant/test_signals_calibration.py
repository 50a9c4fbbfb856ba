"""Calibrations beyond two-point: a fitted polynomial per channel, a measured pump table, oversampling.

Expected values are worked out by hand from the coefficients and table
points written in each test.
"""

import math

import pytest

from qtsd.config import ConfigError, PumpsSection, SensorsSection, parse_config
from qtsd.plant.signals import FAILED, OUT_OF_RANGE, combine_samples_v, convert_channels, flow_for_volts, volts_for_flow

R = 220.0


def volts(ma):
    return ma * 1e-3 * R


def test_linear_polynomial_reads_like_the_two_point_calibration():
    # 0-0.25 m over 4-20 mA is 0.015625 m/mA with the zero at 4 mA: c0 = -0.0625 m.
    poly = SensorsSection(level_polynomial_ma_to_m=[[-0.0625, 0.015625], [], [], []])
    v = [volts(12.0)] * 4
    assert convert_channels(v, poly).levels_m == pytest.approx(convert_channels(v, SensorsSection()).levels_m, abs=1e-12)


def test_quadratic_polynomial_on_one_channel_only():
    sensors = SensorsSection(level_polynomial_ma_to_m=[[], [0.0, 0.01, 0.0001], [], []])
    r = convert_channels([volts(12.0)] * 4, sensors)
    assert r.levels_m[1] == pytest.approx(0.12 + 0.0144, abs=1e-12)  # 0.01*12 + 1e-4*144
    assert r.levels_m[0] == pytest.approx(0.125, abs=1e-12)  # the others keep the two-point calibration


def test_polynomial_clamps_out_of_range_and_fails_a_broken_loop():
    sensors = SensorsSection(level_polynomial_ma_to_m=[[0.0, 0.01, 0.0001]] * 4)
    r = convert_channels([volts(20.8), volts(2.0), volts(3.7), volts(22.0)], sensors)
    assert r.status == (OUT_OF_RANGE, FAILED, OUT_OF_RANGE, FAILED)
    assert r.levels_m[0] == pytest.approx(0.205 + 0.0001 * 20.5**2, abs=1e-12)  # held at 20.5 mA
    assert r.levels_m[2] == pytest.approx(0.038 + 0.0001 * 3.8**2, abs=1e-12)  # held at 3.8 mA
    assert math.isnan(r.levels_m[1]) and math.isnan(r.levels_m[3])


def test_a_polynomial_that_falls_with_the_current_is_refused():
    with pytest.raises(ConfigError, match=r"sensors.*channel 3 is not increasing"):
        parse_config({"sensors": {"level_polynomial_ma_to_m": [[], [], [0.5, -0.01], []]}})
    with pytest.raises(ConfigError, match="channel 1 is not increasing"):
        # rises to its vertex at 10 mA, then falls: not monotone over 3.8-20.5 mA
        parse_config({"sensors": {"level_polynomial_ma_to_m": [[0.0, 0.02, -0.001], [], [], []]}})


TABLE = PumpsSection(
    flow_table_v=[[0.0, 0.5, 1.5, 3.0, 5.0], []],
    flow_table_m3s=[[0.0, 0.0, 2e-6, 5e-6, 8e-6], []],
)


def test_measured_pump_table_interpolates_both_ways():
    # 3.5e-6 lies 1/2 of the way from 2e-6 (1.5 V) to 5e-6 (3.0 V): 2.25 V.
    v = volts_for_flow([3.5e-6, 3.5e-6], TABLE)
    assert v[0] == pytest.approx(2.25, abs=1e-12)
    assert v[1] == pytest.approx(0.5 + 3.5e-6 / 4e-6, abs=1e-12)  # pump B keeps the linear model
    assert flow_for_volts([2.25, 4.0], TABLE)[0] == pytest.approx(3.5e-6, rel=1e-12)
    assert flow_for_volts([4.0, 0.0], TABLE)[0] == pytest.approx(6.5e-6, rel=1e-12)  # 5e-6 + 1/2 of 3e-6


def test_measured_pump_table_dead_zone_stop_and_output_clamp():
    assert volts_for_flow([0.0, 0.0], TABLE)[0] == 0.0  # stopped: 0 V, below the table's dead zone, no flow
    assert volts_for_flow([math.nan, 0.0], TABLE)[0] == 0.0
    assert volts_for_flow([1e-6, 0.0], TABLE)[0] == pytest.approx(1.0)  # running: half-way from 0.5 to 1.5 V
    assert flow_for_volts([0.3, 0.0], TABLE)[0] == 0.0
    assert volts_for_flow([20e-6, 0.0], TABLE)[0] == 5.0  # beyond the table: held at its end, within 0-5 V
    assert flow_for_volts([7.0, 0.0], TABLE)[0] == pytest.approx(8e-6)  # the DAQ clamps 7 V to 5 V


@pytest.mark.parametrize("table_v, table_q, what", [
    ([0.0, 2.0, 1.0], [0.0, 1e-6, 2e-6], "flow_table_v must be strictly increasing"),
    ([0.0, 1.0, 2.0], [0.0, 3e-6, 2e-6], "strictly increasing"),
    ([0.0, 1.0, 2.0], [1e-6, 0.0, 2e-6], "0 over the dead zone"),
    ([0.0, 1.0], [0.0, 1e-6, 2e-6], "same number of points"),
])
def test_non_monotone_pump_tables_are_refused(table_v, table_q, what):
    with pytest.raises(ConfigError, match=what):
        parse_config({"pumps": {"flow_table_v": [table_v, []], "flow_table_m3s": [table_q, []]}})


def test_oversampling_mean_median_and_a_dropout():
    samples = [(1.0, 2.0, 3.0, 1.0), (1.2, 2.0, 3.0, math.nan), (5.0, 2.3, 3.0, 1.0)]
    assert combine_samples_v(samples, "mean")[:3] == pytest.approx((7.2 / 3, 6.3 / 3, 3.0))
    med = combine_samples_v(samples, "median")
    assert med[:3] == (1.2, 2.0, 3.0)  # the 5.0 spike is rejected by the median
    assert math.isnan(med[3])  # a dropout in the burst is a fault
    assert combine_samples_v([(1.0,), (2.0,)], "median") == (1.5,)
