"""One cycle on the simulated driver: what reaches the pumps when the DAQ or the cycle itself misbehaves."""

from __future__ import annotations

import math
import time

import pytest

from drivers.sim import SimDriver
from qtsd.config import Config, DriverSection
from qtsd.control import build_controller
from qtsd.runtime.cycle import ControlCycle, Reading
from qtsd.scenario import DEFAULT_SCENARIO, parse_scenario
from qtsd.runtime.clock import VirtualClock


class SlowSimDriver(SimDriver):
    """The simulated DAQ with a read that takes 50 ms, as a USB device that hangs for a while."""

    def read_channels_v(self):
        time.sleep(0.05)
        return super().read_channels_v()


def _cycle(driver_cls=SimDriver, scenario=DEFAULT_SCENARIO):
    config = Config()
    clock = VirtualClock()
    driver = driver_cls(scenario, config, clock)
    driver.open()
    return ControlCycle(config, driver, build_controller(config)), clock, driver


def test_a_cycle_that_stalls_before_its_write_writes_the_safe_state():
    cycle, clock, driver = _cycle(SlowSimDriver)
    record = cycle.run(0.0, (0.0935, 0.0675), stall_s=0.01).record
    assert record["mode"] == "safe" and record["pump_flow_m3s"] == [0.0, 0.0]
    assert "stalled" in record["fault"]
    assert driver.plant_state()["flow_m3s"] == [0.0, 0.0]
    record = cycle.run(4.0, (0.0935, 0.0675), stall_s=1.0).record  # the same cycle with time to spare
    assert record["mode"] == "auto" and record["pump_flow_m3s"][0] > 0


def test_a_read_gives_a_whole_reading_as_its_constructor_makes_it():
    # read() makes its Reading by tuple.__new__, past the NamedTuple's __new__: every field must be there, in
    # order (a field added to Reading and not to read() would leave the reading short).
    cycle, clock, driver = _cycle()
    for k in range(3):
        clock.t_s = 4.0 * k
        reading = cycle.read(clock.t_s)
        assert type(reading) is Reading and len(reading) == len(Reading._fields)
        assert reading == Reading(**reading._asdict()) and reading.t_s == clock.t_s and reading.fault is None
        assert reading.signals.levels_m and reading.ended >= reading.stall_from
        cycle.write(cycle.update(reading, (0.0935, 0.0675)))


def test_a_daq_that_fails_gets_the_safe_state_and_the_estimate_coasts():
    scenario = parse_scenario({"event": [{"kind": "daq_error", "at_s": 4.0, "duration_s": 8.0}]})
    cycle, clock, driver = _cycle(scenario=scenario)
    first = cycle.run(0.0, (0.0935, 0.0675)).record
    assert first["mode"] == "auto" and first["pump_flow_m3s"][0] > 0
    clock.t_s = 4.0
    failed = cycle.run(4.0, (0.0935, 0.0675)).record
    assert failed["mode"] == "safe" and failed["qp_status"] == "not_run"
    assert failed["pump_flow_m3s"] == [0.0, 0.0] and driver.plant_state()["flow_m3s"] == [0.0, 0.0]
    assert cycle.driver_failed and "read failed" in failed["fault"]
    clock.t_s = 12.0
    back = cycle.run(12.0, (0.0935, 0.0675)).record
    assert back["mode"] == "auto" and not cycle.driver_failed


def test_cycles_the_qp_solved_without_piqp_are_not_solver_failures():
    # At the operating point no limit is active: the MPC uses the unconstrained optimum
    # (qp_status UNCONSTRAINED). More of those in a row than solver_fallback_cycles must
    # neither raise the solver alarm nor force the safe state.
    config = Config()
    h0 = build_controller(config).model.operating_levels_m
    scenario = parse_scenario({"plant": {"gamma_a": 0.25, "gamma_b": 0.25, "initial_levels_m": h0.tolist(),
                                         "sensor_noise_std_m": 0.0}})
    cycle, clock, driver = _cycle(scenario=scenario)
    statuses = []
    for k in range(3 * config.safety.solver_fallback_cycles):
        clock.t_s = 4.0 * k
        record = cycle.run(clock.t_s, (h0[1], h0[3])).record
        statuses.append(record["qp_status"])
        assert record["mode"] == "auto" and "solver_fallback" not in record["alarms"], record
    assert statuses.count("UNCONSTRAINED") > config.safety.solver_fallback_cycles


# -- stuck transmitters, judged against eq. (1) (issue 9.4) --------------------------------------------

PAPER_TRUTH = {"gamma_a": 0.40, "gamma_b": 0.35}  # Table II: the plant is not the model


def _quiet_plant(config, events=(), noise_std_m=0.0):
    """The paper's mismatched plant, noise-free, at the levels the controller holds (its steady state)."""
    h0 = build_controller(config).model.operating_levels_m
    scenario = parse_scenario({"duration_s": 1e5, "plant": {**PAPER_TRUTH, "initial_levels_m": h0.tolist(),
                                                              "sensor_noise_std_m": noise_std_m},
                               "event": list(events)})
    clock = VirtualClock()
    driver = SimDriver(scenario, config, clock)
    driver.open()
    return ControlCycle(config, driver, build_controller(config)), clock, (h0[1], h0[3])


@pytest.mark.slow
@pytest.mark.parametrize("adc_bits", [16, 12])
def test_a_quiet_tank_at_a_steady_state_is_not_stuck_for_an_hour(adc_bits):
    # 16 bits: the USB-4716 (0.005 mm of level a step); 12 bits: coarser than the ADAM-4017+'s 0.001 mA
    # (0.016 mm). Noise-free, every reading repeats for hundreds of cycles: a count of repeats alone
    # called this stuck after 15 cycles and starved the estimator.
    config = Config().model_copy(update={"driver": DriverSection(adc_bits=adc_bits)})
    cycle, clock, setpoint = _quiet_plant(config)
    repeats, longest, last = [0] * 4, [0] * 4, [None] * 4
    for k in range(150 + 900):  # 10 min to settle, then an hour of plant time
        clock.t_s = 4.0 * k
        record = cycle.run(clock.t_s, setpoint).record
        assert record["mode"] == "auto" and not [a for a in record["alarms"] if a.startswith("sensor_")], record
        for i, v in enumerate(record["raw_v"]):
            repeats[i] = repeats[i] + 1 if v == last[i] else 0
            longest[i], last[i] = max(longest[i], repeats[i]), v
    assert min(longest) > config.safety.stuck_cycles  # every reading sat still longer than that at least once
    assert all(math.isfinite(h) for h in record["estimator_levels_m"])


def _first_alarm(cycle, clock, setpoint, start_s, end_s, key, **run):
    for k in range(int(start_s / 4.0), int(end_s / 4.0)):
        clock.t_s = 4.0 * k
        record = cycle.run(clock.t_s, setpoint, **run).record
        if key in record["alarms"]:
            return clock.t_s, record
    return None, record


def test_a_transmitter_frozen_during_a_setpoint_step_is_stuck_within_stuck_cycles():
    config = Config()
    n = config.safety.stuck_cycles
    freeze = {"kind": "sensor_stuck", "at_s": 600.0, "channel": 2, "duration_s": 1e4}
    cycle, clock, setpoint = _quiet_plant(config, [freeze])
    _first_alarm(cycle, clock, setpoint, 0.0, 600.0, "never")
    flagged_s, record = _first_alarm(cycle, clock, (0.110, 0.080), 600.0, 1200.0, "sensor_stuck:h2")
    # The freeze holds the reading of 596 s; the 15th identical reading is at 596 + 14 periods.
    assert flagged_s is not None and flagged_s - 600.0 <= n * 4.0, flagged_s
    assert math.isnan(record["estimator_levels_m"][1])
    assert not [a for a in record["alarms"] if a.startswith("sensor_stuck") and a != "sensor_stuck:h2"]


def test_a_transmitter_frozen_while_the_operator_changes_a_pump_is_stuck_within_stuck_cycles():
    config = Config()
    n = config.safety.stuck_cycles
    freeze = {"kind": "sensor_stuck", "at_s": 600.0, "channel": 1, "duration_s": 1e4}
    cycle, clock, setpoint = _quiet_plant(config, [freeze])
    _, record = _first_alarm(cycle, clock, setpoint, 0.0, 600.0, "never")
    held = record["pump_flow_m3s"]
    # pump A 0.5 ml/s up in manual mode: T1 rises about 0.1 mm/s, h1's reading does not
    flagged_s, _ = _first_alarm(cycle, clock, setpoint, 600.0, 1200.0, "sensor_stuck:h1", mode="manual",
                                manual_flows_m3s=(held[0] + 0.5e-6, held[1]))
    assert flagged_s is not None and flagged_s - 600.0 <= n * 4.0, flagged_s


def test_the_input_step_is_the_drivers_own_from_its_documented_format(region, comedi_library):
    from drivers import make_driver
    from qtsd.config import parse_config

    config = Config()
    assert SimDriver(DEFAULT_SCENARIO, config, VirtualClock()).input_resolution_v == 5.0 / 2 ** 16
    coarse = Config().model_copy(update={"driver": DriverSection(adc_bits=12)})
    assert SimDriver(DEFAULT_SCENARIO, coarse, VirtualClock()).input_resolution_v == 5.0 / 2 ** 12
    # ADAM-4017+: mA in engineering units, +dd.ddd, so 1 uA at +-20 mA (ADAM-5000/TCP and ADAM-4000
    # manuals, appendix B.1, analog input formats), across the 220 ohm shunt the driver multiplies by.
    adam = parse_config({"driver": {"kind": "adam", "port": "/dev/null"}})
    assert make_driver(adam).input_resolution_v == pytest.approx(1e-6 * 220.0)
    shunt = parse_config({"driver": {"kind": "adam", "port": "/dev/null"}, "sensors": {"shunt_resistance_ohm": 250.0}})
    assert make_driver(shunt).input_resolution_v == pytest.approx(1e-6 * 250.0)
    # DAQNavi: the USB-4716's 16 bits over the configured range.
    daqnavi = parse_config({"driver": {"kind": "daqnavi", "input_range": "0-10V"}})
    assert make_driver(daqnavi).input_resolution_v == pytest.approx(10.0 / 2 ** 16)
    # Comedi: the board's own range / maxdata, known once open (the double: 16 bits, 0-5 V picked).
    comedi = parse_config({"driver": {"kind": "comedi", "device": str(region.path), "library": str(comedi_library)}})
    driver = make_driver(comedi)
    assert driver.input_resolution_v is None
    driver.open()
    try:
        assert driver.input_resolution_v == pytest.approx(5.0 / 65535)
    finally:
        driver.close()

