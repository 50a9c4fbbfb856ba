"""A closed loop through a hardware driver and its test double, on virtual time.

The simulated plant (drivers.sim, the paper's plant with its true split
ratios) produces the volts at the DAQ's pins; the test hands them to the
double (``serve``); ControlCycle reads them through the driver under test,
runs the controller and writes the pumps through the driver; the test takes
what the double recorded (``written_v``) back to the plant's pump drives.
The plant is advanced by the paper's 4 s period between cycles.
"""

from __future__ import annotations

from qtsd.config import Config, DriverSection
from qtsd.control import build_controller
from qtsd.runtime.cycle import ControlCycle
from qtsd.scenario import parse_scenario

# The paper's experiment (Table II): true split ratios 0.40/0.35 against the
# model's 0.25/0.25, started away from the operating point. No sensor noise,
# so the final error is the loop's, not the noise's.
PAPER_PLANT = {"gamma_a": 0.40, "gamma_b": 0.35, "initial_levels_m": [0.06, 0.05, 0.05, 0.04],
               "sensor_noise_std_m": 0.0}
SETPOINT_M = (0.0935, 0.0675)


def run_closed_loop(config: Config, driver, serve, written_v, cycles: int, setpoint_m=SETPOINT_M,
                    before_cycle=None):
    """Run ``cycles`` cycles; returns (plant, records). ``serve(volts4)`` and ``written_v() -> volts2``."""
    now = [0.0]
    scenario = parse_scenario({"duration_s": cycles * config.controller.period_s + 1, "plant": PAPER_PLANT})
    # The plant's transmitters and pumps are those of the config; its own ADC is made ideal (24 bit)
    # so that the only quantisation in the loop is the double's.
    from drivers.sim import SimDriver

    plant = SimDriver(scenario, config.model_copy(update={"driver": DriverSection(adc_bits=24)}), lambda: now[0])
    plant.open()
    cycle = ControlCycle(config, driver, build_controller(config))
    records = []
    for k in range(cycles):
        now[0] = k * config.controller.period_s
        if before_cycle is not None:
            before_cycle(k)
        serve(plant.read_channels_v())
        records.append(cycle.run(now[0], setpoint_m).record)
        plant.write_outputs_v(written_v())
    now[0] = cycles * config.controller.period_s
    plant.read_channels_v()  # advance the plant over the last period
    return plant.plant, records
