"""The gain check stays quiet on ordinary disturbances (issue 19), with both controllers, with and without noise.

Before, the fit Z = alpha Q1 + beta Q2 took the controller's answer to an outflow it had not been told of
for the split: under the LQR, leak-and-valve.toml raised model_gain_mismatch at 348 s, and T4's outlet
opened from 6.2 to 7.0 mm^2 (t4-valve-opened.toml, noise-free, MPC) gave gamma 0.59/0.71 "measured" on a
0.35/0.30 plant. The set is the issue's: every shipped scenario but wrong-gain-sign.toml, each outlet
(and wall hole) 20 % wider and narrower, a leak of up to 1 mm^2 in each tank, each pump failing, each
transmitter biased. The disturbances hit the Table II plant (gamma 0.40/0.35 against the model's
0.25/0.25) at 300 s, 200 s before the setpoint step, so that one window of the fit holds both.
Each run goes through the dry run (qtsd.sim.dry_run): the real controller, safety layer and plant.
The LQR is `qtsd compare`'s (qtsd.tools.compare runs run_scenario(..., "lqr")). The set is not too easy:
with the fit of before (commit cd49f64) 39 of these 144 runs raise the alarm.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from qtsd.config import Config
from qtsd.sim.dry_run import run_scenario
from qtsd.scenario import load_scenario, parse_scenario

CONFIG = Config()
SCENARIOS = Path(__file__).resolve().parents[2] / "config" / "scenarios"
# weekend.toml is three days of plant time (20 s a run): the slow lane's (tests/helpers/lanes.py)
SHIPPED = [pytest.param(stem, marks=pytest.mark.slow) if stem == "weekend" else stem
           for stem in sorted(p.stem for p in SCENARIOS.glob("*.toml") if p.stem != "wrong-gain-sign")]
# The weekend is run as it ships (the MPC, 0.5 mm noise), from the session's one run of it: its other three
# variants took 20-30 s each and met nothing the shorter scenarios do not meet with both controllers and noises.
WEEKEND_AS_SHIPPED = ("weekend", "mpc", "noise 0.5 mm")
NOISES = {"noise-free": 0.0, "noise 0.5 mm": 0.0005}
CONTROLLERS = ("mpc", "lqr")
OUTLETS_M2 = CONFIG.model.outlet_areas_m2  # the Table II plant has the model's outlets


def _events():
    """name -> the event list, each at 300 s on the Table II plant."""
    cases = {}
    for tank in (1, 2, 3, 4):
        for factor in (0.8, 1.2):
            cases[f"outlet T{tank} x{factor}"] = [
                {"kind": "outlet_area", "at_s": 300.0, "tank": tank, "area_m2": OUTLETS_M2[tank - 1] * factor}]
        for area in (0.3e-6, 1.0e-6):
            cases[f"leak T{tank} {area * 1e6:g} mm2"] = [{"kind": "leak", "at_s": 300.0, "tank": tank,
                                                         "area_m2": area}]
        for bias in (-0.003, 0.003):  # below level_jump_margin_m: no check on one sensor sees it
            cases[f"bias h{tank} {bias * 1e3:+g} mm"] = [{"kind": "sensor_bias", "at_s": 300.0, "channel": tank,
                                                         "bias_m": bias}]
    for pump in (1, 2):
        cases[f"pump {'AB'[pump - 1]} fails 60 s"] = [{"kind": "pump_fail", "at_s": 300.0, "pump": pump,
                                                      "duration_s": 60.0}]
    return cases


EVENTS = _events()


def gain_alarms(scenario, kind: str) -> list[float]:
    """The times of the cycles in which model_gain_mismatch stood."""
    raised = []

    def watch(runner, t_s, record, truth):
        if "model_gain_mismatch" in record["alarms"]:
            raised.append(t_s)

    run_scenario(scenario, CONFIG, kind, observers=(watch,))
    return raised


def with_noise(data: dict, noise_m: float) -> dict:
    data["plant"]["sensor_noise_std_m"] = noise_m
    return data


CASES = [pytest.param(*case, id="-".join(case), marks=list(getattr(stem, "marks", ())))
         for stem in SHIPPED for kind in CONTROLLERS for noise in NOISES
         if (case := (getattr(stem, "values", (stem,))[0], kind, noise))[0] != "weekend" or case == WEEKEND_AS_SHIPPED]


@pytest.mark.parametrize("name, kind, noise", CASES)
def test_no_shipped_scenario_raises_it(name, kind, noise):
    scenario = load_scenario(SCENARIOS / f"{name}.toml")
    if name == "weekend" and kind == "mpc" and scenario.plant.sensor_noise_std_m == NOISES[noise]:
        # the scenario as it ships: the session's one run of it (tests/helpers/weekend.py) is this very run
        from helpers.weekend import weekend_run

        _, run = weekend_run()
        assert len(run.cycles) == scenario.duration_s / CONFIG.controller.period_s
        assert [c["t_s"] for c in run.cycles if "model_gain_mismatch" in c["alarms"]] == []
        return
    data = with_noise(scenario.model_dump(), NOISES[noise])
    assert gain_alarms(parse_scenario(data), kind) == []


@pytest.mark.parametrize("noise", NOISES)
@pytest.mark.parametrize("kind", CONTROLLERS)
@pytest.mark.parametrize("case", EVENTS)
def test_an_ordinary_disturbance_does_not_raise_it(case, kind, noise):
    data = with_noise(load_scenario(SCENARIOS / "paper-table2.toml").model_dump(), NOISES[noise])
    data.update(duration_s=1000.0, event=EVENTS[case])
    assert gain_alarms(parse_scenario(data), kind) == []

