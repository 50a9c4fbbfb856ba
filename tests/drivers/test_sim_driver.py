"""drivers.sim: the simulated quadruple-tank rig behind the Driver interface.

The clock is the documented interface: a zero-argument callable the loop
owns. Here it is a list cell the test sets. Expected numbers come from the
physics by hand: eq. (5) steady states, the 4-20 mA transmitter over
0-0.25 m into 220 ohm, the pump's 4e-6 m^3/s per volt above 0.5 V.
"""

import math

import numpy as np
import pytest

from drivers.base import DriverError
from drivers.sim import SimDriver
from qtsd.config import Config, DriverSection
from qtsd.scenario import parse_scenario
from qtsd.plant.signals import convert_channels

G = 9.8
R_OHM = 220.0
SPAN_M = 0.25
A_WALL, A2, A4 = 8.5e-6, 6.0e-6, 6.7e-6
VOLT_STEP_16 = 5.0 / 2**16
LEVEL_STEP_16 = VOLT_STEP_16 / R_OHM / 16e-3 * SPAN_M  # one ADC code in metres, 5.4 um
# Pump drive for q1 = 8e-6 and q2 = 7.5e-6 m^3/s: V = 0.5 + q / 4e-6.
V_Q1, V_Q2 = 2.5, 2.375
Q1, Q2 = 8e-6, 7.5e-6


def level_from_volts(v):
    """Hand conversion: I = V / 220 ohm; 4 mA = 0 m, 20 mA = 0.25 m."""
    return (v / R_OHM - 4e-3) / 16e-3 * SPAN_M


def eq5(q1, q2, ga, gb, a1=A_WALL, a2=A2, a3=A_WALL, a4=A4):
    """Eq. (5) of the paper (ERRATA.md), written out here independently of qtsd.plant.physics."""
    h2 = ((1 - ga) * q1 + gb * q2) ** 2 / (a2**2 * 2 * G)
    h4 = (ga * q1 + (1 - gb) * q2) ** 2 / (a4**2 * 2 * G)
    h1 = h2 + ((1 - ga) * q1 / a1) ** 2 / (2 * G)
    h3 = h4 + ((1 - gb) * q2 / a3) ** 2 / (2 * G)
    return [h1, h2, h3, h4]


def make(plant=None, events=(), seed=0, config=None):
    now = [0.0]
    scenario = parse_scenario({"seed": seed, "plant": plant or {}, "event": list(events)})
    driver = SimDriver(scenario, config or Config(), lambda: now[0])
    driver.open()
    return driver, now


def run_to(driver, now, t_end, period_s=4.0):
    """Read every period like the loop does, up to t_end."""
    while now[0] < t_end:
        now[0] = min(now[0] + period_s, t_end)
        driver.read_channels_v()


TRUE = {"gamma_a": 0.40, "gamma_b": 0.35}


def test_settles_to_eq5_steady_state_of_the_true_gammas():
    d, now = make(TRUE)
    d.write_outputs_v([V_Q1, V_Q2])
    run_to(d, now, 3000.0)
    expected = eq5(Q1, Q2, 0.40, 0.35)  # about (0.094, 0.078, 0.044, 0.027) m
    state = d.plant_state()
    assert state["t_s"] == 3000.0
    assert state["flow_m3s"] == pytest.approx([Q1, Q2], rel=1e-12)
    assert state["levels_m"] == pytest.approx(expected, abs=1e-6)
    read = [level_from_volts(v) for v in d.read_channels_v()]
    assert read == pytest.approx(expected, abs=LEVEL_STEP_16)


def test_dry_run_is_calibrated_perfectly_with_qtsd_signals():
    d, now = make({**TRUE, "initial_levels_m": [0.12, 0.09, 0.07, 0.05]})
    now[0] = 17.0
    reading = convert_channels(d.read_channels_v(), Config().sensors)
    assert reading.levels_m == pytest.approx(d.plant_state()["levels_m"], abs=LEVEL_STEP_16)


def test_adc_reads_whole_codes_of_range_over_two_to_the_bits():
    config = Config(driver=DriverSection(adc_bits=8))
    step_v = 5.0 / 256  # 19.5 mV; noise of 1 mm is 14 mV, so neighbouring codes show up
    d, now = make({"sensor_noise_std_m": 0.001, "initial_levels_m": [0.1] * 4}, config=config)
    values = np.array([d.read_channels_v() for _ in range(500)]).ravel()
    codes = values / step_v
    assert np.allclose(codes, np.round(codes), atol=1e-9)
    distinct = np.unique(values)
    assert len(distinct) > 3
    assert np.min(np.diff(distinct)) == pytest.approx(step_v, rel=1e-9)


def test_default_adc_is_16_bit_over_0_to_5_v():
    d, now = make({"sensor_noise_std_m": 0.001})
    codes = np.array([d.read_channels_v() for _ in range(50)]).ravel() / VOLT_STEP_16
    assert np.allclose(codes, np.round(codes), atol=1e-6)


def test_noise_has_the_configured_std_and_no_bias():
    d, now = make({"sensor_noise_std_m": 0.001, "initial_levels_m": [0.1, 0.08, 0.06, 0.04]})
    now[0] = 1.0
    truth = d.plant_state()["levels_m"]
    levels = np.array([[level_from_volts(v) for v in d.read_channels_v()] for _ in range(4000)])
    # 4000 samples: the std is known to about 1.1 %, the mean to 1.6e-5 m.
    assert levels.std(axis=0) == pytest.approx([0.001] * 4, rel=0.05)
    assert levels.mean(axis=0) == pytest.approx(truth, abs=8e-5)


def test_same_seed_same_reads_different_seed_different_reads():
    plant = {"sensor_noise_std_m": 0.001}

    def reads(seed):
        d, now = make(plant, seed=seed)
        out = []
        for k in range(20):
            now[0] = 4.0 * k
            out.append(d.read_channels_v())
        return out

    assert reads(7) == reads(7)
    assert reads(7) != reads(8)


def test_sensor_open_reads_zero_volts_for_its_duration_then_recovers():
    d, now = make(events=[{"kind": "sensor_open", "at_s": 10.0, "channel": 2, "duration_s": 20.0}])
    now[0] = 9.0
    assert d.read_channels_v()[1] > 0.8  # 4 mA is 0.88 V
    for t in (10.0, 20.0, 29.9):
        now[0] = t
        v = d.read_channels_v()
        assert v[1] == 0.0
        assert min(v[0], v[2], v[3]) > 0.8  # only channel 2 is broken
    now[0] = 30.0
    v = d.read_channels_v()
    assert level_from_volts(v[1]) == pytest.approx(d.plant_state()["levels_m"][1], abs=LEVEL_STEP_16)


def test_sensor_stuck_holds_the_last_output_then_follows_the_level_again():
    d, now = make({**TRUE, "initial_levels_m": [0.0] * 4},
                  events=[{"kind": "sensor_stuck", "at_s": 10.0, "channel": 1, "duration_s": 50.0}])
    d.write_outputs_v([5.0, 5.0])  # filling fast: the true level moves
    now[0] = 8.0
    held = d.read_channels_v()[0]
    for t in (12.0, 30.0, 59.0):
        now[0] = t
        v = d.read_channels_v()
        assert v[0] == held
        assert v[1] > 0.88  # the other channels keep following the water
    assert d.plant_state()["levels_m"][0] > level_from_volts(held) + 0.02
    now[0] = 60.0
    assert level_from_volts(d.read_channels_v()[0]) == pytest.approx(d.plant_state()["levels_m"][0],
                                                                     abs=LEVEL_STEP_16)


def test_sensor_bias_shifts_the_reading_by_bias_from_its_time():
    # 0.01 m of bias is 0.01 / 0.25 * 16 mA * 220 ohm = 0.1408 V.
    bias = {"kind": "sensor_bias", "at_s": 10.0, "channel": 3, "bias_m": 0.01}
    biased, now_b = make(TRUE, events=[bias])
    clean, now_c = make(TRUE)
    for d in (biased, clean):
        d.write_outputs_v([V_Q1, V_Q2])
    for t in (5.0, 10.0, 100.0):
        now_b[0] = now_c[0] = t
        vb, vc = biased.read_channels_v(), clean.read_channels_v()
        shift = 0.1408 if t >= 10.0 else 0.0
        assert vb[2] - vc[2] == pytest.approx(shift, abs=2 * VOLT_STEP_16)
        assert (vb[0], vb[1], vb[3]) == (vc[0], vc[1], vc[3])
    assert biased.plant_state()["levels_m"] == clean.plant_state()["levels_m"]  # the water is not biased


def test_bias_beyond_the_span_saturates_at_20_5_ma():
    d, now = make({"initial_levels_m": [0.19, 0.0, 0.0, 0.0]},
                  events=[{"kind": "sensor_bias", "at_s": 0.0, "channel": 1, "bias_m": 0.1}])
    # 0.29 m would be 22.56 mA; an NE43 transmitter stops at 20.5 mA = 4.51 V.
    assert d.read_channels_v()[0] == pytest.approx(20.5e-3 * R_OHM, abs=VOLT_STEP_16)


def test_pump_fail_gives_no_flow_for_its_duration_then_recovers():
    d, now = make(TRUE, events=[{"kind": "pump_fail", "at_s": 20.0, "pump": 1, "duration_s": 30.0}])
    d.write_outputs_v([V_Q1, V_Q2])
    assert d.plant_state()["flow_m3s"] == pytest.approx([Q1, Q2])
    now[0] = 25.0
    assert d.plant_state()["flow_m3s"] == pytest.approx([0.0, Q2])
    now[0] = 40.0
    d.write_outputs_v([5.0, V_Q2])  # telling a failed pump more does nothing
    assert d.plant_state()["flow_m3s"] == pytest.approx([0.0, Q2])
    now[0] = 50.0
    assert d.plant_state()["flow_m3s"] == pytest.approx([18e-6, Q2])  # 4e-6 * (5 - 0.5)


def test_events_take_effect_at_their_time_however_often_the_loop_reads():
    events = [{"kind": "pump_fail", "at_s": 20.0, "pump": 1, "duration_s": 30.0},
              {"kind": "leak", "at_s": 35.0, "tank": 2, "area_m2": 2e-6}]
    once, now_o = make(TRUE, events=events)
    often, now_f = make(TRUE, events=events)
    clean, now_c = make(TRUE)
    for d in (once, often, clean):
        d.write_outputs_v([V_Q1, V_Q2])
    now_o[0] = 100.0
    run_to(often, now_f, 100.0, period_s=1.0)
    now_c[0] = 100.0
    # The two runs split the 100 s differently, so the integrator takes different steps (2 s where no level
    # is near a kink, qtsd.plant.physics.SMOOTH_STEP_S): they agree within its error bound (0.2 um a
    # period, tests/plant/test_integration_error.py), far below an ADC code (LEVEL_STEP_16, 5.4 um); a leak
    # or a pump failure taking effect late, or twice, would move T1 by millimetres (the last line).
    assert once.plant_state()["levels_m"] == pytest.approx(often.plant_state()["levels_m"], abs=1e-7)
    assert once.plant_state()["levels_m"][0] < clean.plant_state()["levels_m"][0] - 0.01


def test_daq_error_raises_only_during_its_window():
    d, now = make(events=[{"kind": "daq_error", "at_s": 10.0, "duration_s": 5.0}])
    now[0] = 9.9
    d.read_channels_v()
    for t in (10.0, 12.0, 14.99):
        now[0] = t
        with pytest.raises(DriverError, match="daq_error"):
            d.read_channels_v()
    now[0] = 15.0
    assert all(math.isfinite(v) for v in d.read_channels_v())


def test_leak_lowers_the_tank_to_the_steady_state_of_the_bigger_outlet():
    # A 2e-6 m^2 leak from T2 adds to a2: h2 = (inflow / (a2 + leak))^2 / 2g;
    # h1 - h2 still carries (1 - ga) q1 through a1.
    d, now = make(TRUE, events=[{"kind": "leak", "at_s": 2000.0, "tank": 2, "area_m2": 2e-6}])
    d.write_outputs_v([V_Q1, V_Q2])
    now[0] = 2000.0
    before = d.plant_state()["levels_m"]
    now[0] = 5000.0
    into_t2 = 0.6 * Q1 + 0.35 * Q2
    h2 = (into_t2 / (A2 + 2e-6)) ** 2 / (2 * G)  # 0.0440 m, from 0.078 m without the leak
    h1 = h2 + (0.6 * Q1 / A_WALL) ** 2 / (2 * G)
    levels = d.plant_state()["levels_m"]
    assert levels[:2] == pytest.approx([h1, h2], abs=1e-6)
    assert levels[2:] == pytest.approx(eq5(Q1, Q2, 0.40, 0.35)[2:], abs=1e-6)  # T3, T4 untouched
    assert before == pytest.approx(eq5(Q1, Q2, 0.40, 0.35), abs=1e-6)  # no leak before its time


@pytest.mark.parametrize("tank, area", [(2, 4e-6), (1, 5e-6), (4, 9e-6), (3, 4e-6)])
def test_outlet_area_change_moves_the_steady_state(tank, area):
    d, now = make(TRUE, events=[{"kind": "outlet_area", "at_s": 50.0, "tank": tank, "area_m2": area}])
    d.write_outputs_v([V_Q1, V_Q2])
    now[0] = 4000.0
    holes = {"a1": A_WALL, "a2": A2, "a3": A_WALL, "a4": A4}
    holes[f"a{tank}"] = area  # tanks 1 and 3: the hole in the wall to T2 / T4
    expected = eq5(Q1, Q2, 0.40, 0.35, **holes)
    assert max(expected) < 0.2  # the case is meant to stay below the top
    assert d.plant_state()["levels_m"] == pytest.approx(expected, abs=1e-6)
    assert expected != pytest.approx(eq5(Q1, Q2, 0.40, 0.35), abs=1e-3)


def test_overflow_a_tank_fed_at_maximum_with_its_outlet_shut_stays_at_the_top():
    d, now = make(TRUE, events=[{"kind": "outlet_area", "at_s": 0.0, "tank": 2, "area_m2": 0.0}])
    d.write_outputs_v([0.0, 5.0])  # pump B flat out into T2 (and T3); a2 shut
    highest = 0.0
    for k in range(1, 400):
        now[0] = 4.0 * k
        levels = d.plant_state()["levels_m"]
        highest = max(highest, *levels)
        assert all(math.isfinite(v) for v in d.read_channels_v())
    assert highest <= 0.20
    assert levels[1] == pytest.approx(0.20, abs=1e-12)
    assert level_from_volts(d.read_channels_v()[1]) == pytest.approx(0.20, abs=LEVEL_STEP_16)


def test_reverse_flow_t2_drains_back_into_t1_without_nan():
    d, now = make({"initial_levels_m": [0.02, 0.15, 0.05, 0.03]})  # pumps off at power-up
    # Initial back flow a1 sqrt(2 g 0.13) = 1.36e-5 m^3/s raises h1 by 4 mm/s.
    now[0] = 2.0
    levels = d.plant_state()["levels_m"]
    assert levels[0] > 0.02 + 0.005
    assert levels[1] < 0.15
    assert level_from_volts(d.read_channels_v()[0]) > 0.025
    for k in range(1, 500):
        now[0] = 2.0 + 4.0 * k
        assert all(math.isfinite(v) for v in d.read_channels_v())
        levels = d.plant_state()["levels_m"]
        assert all(math.isfinite(h) and 0.0 <= h <= 0.2 for h in levels)
    assert max(levels) < 0.002  # after 2000 s with the pumps off the rig is (nearly) empty


def test_pump_model_dead_zone_and_output_max():
    d, now = make()
    for volts, flows in (([0.3, 0.5], [0.0, 0.0]), ([2.5, 1.0], [8e-6, 2e-6]), ([7.0, 5.0], [18e-6, 18e-6])):
        d.write_outputs_v(volts)
        assert d.plant_state()["flow_m3s"] == pytest.approx(flows, rel=1e-12, abs=1e-18)


def test_clock_going_backwards_is_an_error():
    d, now = make()
    now[0] = 10.0
    d.read_channels_v()
    now[0] = 9.0
    with pytest.raises(DriverError, match="backwards"):
        d.read_channels_v()


def test_on_a_paced_clock_a_stalled_loop_leaves_the_plant_one_period_on_not_the_walls_worth():
    # `qtsd run --speed 400` on this driver: the loop writes full flow, then loses the CPU for 0.5 s
    # (200 s of plant time on the wall). The paced clock (qtsd.runtime.clock) holds the plant at
    # the next cycle's start, so the tanks are where one period at full flow takes them, as with a
    # loop that came on time; an unpaced clock runs the 200 s, and T1 fills to the top.
    from qtsd.runtime.clock import MonotonicClock

    low = {**TRUE, "initial_levels_m": [0.04, 0.04, 0.04, 0.04]}
    on_time, now = make(low)
    on_time.write_outputs_v([5.0, 5.0])  # both pumps flat out
    now[0] = 4.0
    one_period_m = on_time.plant_state()["levels_m"]

    def after_stall(paced: bool):
        wall = [50.0]
        clock = MonotonicClock(4.0, 400.0, wait=lambda deadline: None, monotonic=lambda: wall[0], paced=paced)
        scenario = parse_scenario({"seed": 0, "plant": low})
        driver = SimDriver(scenario, Config(), clock)
        driver.open()
        clock.start()
        clock.begin(0)
        driver.read_channels_v()
        driver.write_outputs_v([5.0, 5.0])
        wall[0] += 0.5  # SIGSTOP
        return driver.plant_state()

    paced = after_stall(paced=True)
    assert paced["t_s"] == 4.0 and paced["levels_m"] == pytest.approx(one_period_m, abs=1e-12)
    unpaced = after_stall(paced=False)
    assert unpaced["t_s"] == pytest.approx(200.0) and unpaced["levels_m"][0] == pytest.approx(0.20, abs=1e-9)


@pytest.mark.parametrize("noise_m", [0.0, 0.0005, 0.05])
def test_a_read_without_sensor_events_gives_the_volts_of_the_general_chain_to_the_bit(noise_m):
    # A scenario with no sensor event reads through one pass written out for the four channels; it must
    # be the general chain (noise, transmitter clamp, shunt, ADC clamp) exactly, the noise stream included.
    # 0.05 m of noise and a plant filled past the calibration's top reach both clamps of the transmitter
    # (3.8 and 20.5 mA); a 2.5 V range with a 300 ohm shunt puts the ADC's top code below 20.5 mA.
    config = Config(sensors={"shunt_resistance_ohm": 300.0}, driver={"kind": "sim", "adc_range_v": [0.0, 5.0]})
    plant = {**TRUE, "sensor_noise_std_m": noise_m, "initial_levels_m": [0.2, 0.0, 0.19, 0.001]}
    written, general = make(plant, seed=3, config=config), make(plant, seed=3, config=config)
    general[0]._plain_read = False
    assert written[0]._plain_read
    volts = [(5.0, 0.0), (0.0, 5.0), (2.5, 2.0), (0.0, 0.0)]
    codes, currents = set(), set()
    for k in range(1, 400):  # past 256 reads: the noise's second block
        for driver, now in (written, general):
            now[0] = 4.0 * k
            if k % 50 == 0:
                driver.write_outputs_v(volts[k // 50 % 4])
        a, b = written[0].read_channels_v(), general[0].read_channels_v()
        assert repr(a) == repr(b), f"read {k}: {a} against {b}"
        assert written[0]._last_current_a == general[0]._last_current_a
        codes |= {round(v / (5.0 / 2**16)) for v in a}
        currents |= set(written[0]._last_current_a)
    if noise_m == 0.05:  # the clamps were reached: the transmitter's both ends, the ADC's top code
        assert {3.8e-3, 20.5e-3} <= currents and 2**16 - 1 in codes
