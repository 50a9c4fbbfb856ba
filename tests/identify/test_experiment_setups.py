"""The simulated rig in the set-ups of Section II.B: a wall taken out, an outlet shut, a pump off-calibration.

Expected values by hand: eq. (2) integrated in closed form, conservation of
water, the pump law q = k (V - V0) with the scenario's true k and V0.
"""

import math

import pytest

from drivers.sim import SimDriver
from qtsd.config import Config
from qtsd.scenario import load_scenario, parse_scenario
from qtsd.plant.signals import convert_channels

G, AREA = 9.8, 0.0033


def make(plant, events=()):
    now = [0.0]
    driver = SimDriver(parse_scenario({"plant": plant, "event": list(events)}), Config(), lambda: now[0])
    driver.open()
    return driver, now


def levels_at(driver, now, t_s):
    now[0] = t_s
    return convert_channels(driver.read_channels_v(), Config().sensors).levels_m


def test_a_removed_wall_evens_out_the_pair_by_volume_and_drains_by_eq_2():
    a2 = 5.5e-6
    d, now = make({"wall_removed_t1_t2": True, "initial_levels_m": [0.16, 0.08, 0.05, 0.03],
                   "outlet_areas_m2": [8.5e-6, a2, 8.5e-6, 6.7e-6]})
    d.write_outputs_v((0.0, 0.0))  # pumps stopped
    h0 = (0.16 + 0.08) / 2  # equal areas: the water of both tanks at one level
    h = levels_at(d, now, 0.0)
    assert h[0] == pytest.approx(h0, abs=1e-5) and h[1] == pytest.approx(h0, abs=1e-5)
    for t in (60.0, 120.0):
        expected = (math.sqrt(h0) - a2 * math.sqrt(2 * G) * t / (2 * 2 * AREA)) ** 2  # eq. (2), ERRATA.md
        h = levels_at(d, now, t)
        assert h[0] == pytest.approx(expected, abs=2e-5)  # the ADC step is 5 um
        assert h[1] == pytest.approx(expected, abs=2e-5)


def test_with_the_wall_in_place_the_same_rig_keeps_two_levels():
    d, now = make({"initial_levels_m": [0.16, 0.08, 0.05, 0.03]})
    d.write_outputs_v((0.0, 0.0))
    h = levels_at(d, now, 4.0)
    assert h[0] - h[1] > 0.05


def test_a_shut_outlet_keeps_the_water_of_the_pair_while_the_levels_meet():
    d, now = make({"initial_levels_m": [0.15, 0.05, 0.05, 0.03], "outlet_areas_m2": [8.5e-6, 0.0, 8.5e-6, 6.7e-6]})
    d.write_outputs_v((0.0, 0.0))
    h = levels_at(d, now, 600.0)
    assert h[0] == pytest.approx(0.10, abs=2e-5) and h[1] == pytest.approx(0.10, abs=2e-5)


def test_the_true_pump_may_differ_from_the_configured_calibration():
    d, now = make({"pump_flow_per_volt_m3s": [4.4e-6, 3.7e-6], "pump_zero_flow_voltage_v": [0.62, 0.55]})
    d.write_outputs_v((2.5, 0.55))
    assert d.plant.flows_m3s == pytest.approx((4.4e-6 * (2.5 - 0.62), 0.0))


def test_the_setups_are_scenario_keys(tmp_path):
    path = tmp_path / "s.toml"
    path.write_text("[plant]\nwall_removed_t3_t4 = true\noutlet_areas_m2 = [8.5e-6, 0.0, 8.5e-6, 6.7e-6]\n")
    s = load_scenario(path)
    assert s.plant.wall_removed_t3_t4 and s.plant.outlet_areas_m2[1] == 0.0
