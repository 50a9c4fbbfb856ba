"""What docs/safety.md states that no other test held: the order of the status's alarm list, and the figures
the page computes from the rig (the input steps of the ADCs, how fast a pump at its flow limit fills a tank).

The figures are read off the page and computed from the real drivers and the default configuration, so a
change of either that the page does not follow fails here."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from qtsd.config import Config
from qtsd.safety.alarms import (ACTIVE_ACKNOWLEDGED, ACTIVE_UNACKNOWLEDGED, CLEARED_UNACKNOWLEDGED,
                                AlarmRegister)

ROOT = Path(__file__).resolve().parents[2]
PAGE = re.sub(r"\s+", " ", (ROOT / "docs" / "safety.md").read_text())


def test_the_status_lists_waiting_alarms_first_active_then_cleared_then_acknowledged_latest_first():
    """"`qtsd ctl status` lists the alarms that wait for the operator first (active, then cleared), then the
    acknowledged ones, the latest first within each." """
    assert "lists the alarms that wait for the operator first (active, then cleared), then the acknowledged " \
           "ones, the latest first within each" in PAGE
    events = []
    register = AlarmRegister(events.append)
    raise_at = {"blind:T2": 10, "sensor_failed:h2": 20, "flow_mismatch:T1": 30, "sensor_stuck:h4": 40,
                "sensor_failed:h1": 50, "blind:T1": 60, "cycle_overrun": 70}
    for key, t_s in raise_at.items():
        register.now_s = t_s
        register.set(key, True, f"{key} is on")
    register.now_s = 80
    register.acknowledge("flow_mismatch:T1")  # acknowledged, still active
    register.acknowledge("sensor_failed:h1")
    for key in ("blind:T2", "sensor_stuck:h4"):  # cleared before anyone saw them
        register.set(key, False, "")
    listed = [(row["alarm"], row["state"]) for row in register.listed()]
    assert listed == [
        ("cycle_overrun", ACTIVE_UNACKNOWLEDGED), ("blind:T1", ACTIVE_UNACKNOWLEDGED),
        ("sensor_failed:h2", ACTIVE_UNACKNOWLEDGED),
        ("sensor_stuck:h4", CLEARED_UNACKNOWLEDGED), ("blind:T2", CLEARED_UNACKNOWLEDGED),
        ("sensor_failed:h1", ACTIVE_ACKNOWLEDGED), ("flow_mismatch:T1", ACTIVE_ACKNOWLEDGED),
    ]


def _level_per_volt_m(config: Config) -> float:
    """The default two-point calibration: level span over the 16 mA span across the shunt."""
    s = config.sensors
    return (s.level_at_20ma_m[0] - s.level_at_4ma_m[0]) / (16e-3 * s.shunt_resistance_ohm)


def test_the_adc_steps_the_page_gives_in_mm_of_level_are_the_drivers():
    """"a 16-bit USB-4716 resolves 0.005 mm of level and an ADAM-4017+ 0.016 mm" (with the default range, shunt
    and calibration), from each driver's `input_resolution_v`."""
    from drivers import make_driver

    daqnavi = Config.model_validate({"driver": {"kind": "daqnavi"}})
    adam = Config.model_validate({"driver": {"kind": "adam"}})
    usb_mm = make_driver(daqnavi).input_resolution_v * _level_per_volt_m(daqnavi) * 1e3
    adam_mm = make_driver(adam).input_resolution_v * _level_per_volt_m(adam) * 1e3
    said = re.search(r"16-bit USB-4716 resolves ([\d.]+) mm of level and an ADAM-4017\+ ([\d.]+) mm", PAGE)
    assert said, "the sentence moved"
    assert f"{usb_mm:.3f}" == said.group(1) and f"{adam_mm:.3f}" == said.group(2), (usb_mm, adam_mm)


def test_the_overflow_figures_for_the_watchdog_relay_follow_from_the_flow_limit_and_the_tank():
    """"the flow limit (13.85e-6 m³/s) into one tank of 0.0033 m² raises it 4.2 mm/s, 3.4 cm in two periods
    (8 s)" """
    config = Config()
    flow, area, period = config.limits.flow_max_m3s, config.model.tank_areas_m2[0], config.controller.period_s
    said = re.search(r"the flow limit \(([\d.e-]+) m³/s\) into one tank of ([\d.]+) m² raises it ([\d.]+) mm/s, "
                     r"([\d.]+) cm in two periods \((\d+) s\)", PAGE)
    assert said, "the sentence moved"
    assert float(said.group(1)) == flow and float(said.group(2)) == area
    assert f"{flow / area * 1e3:.1f}" == said.group(3)
    assert f"{flow / area * 2 * period * 1e2:.1f}" == said.group(4) and float(said.group(5)) == 2 * period


@pytest.mark.slow  # three days of plant time: 64,800 cycles, about 35 s on the 2-core sandbox
def test_the_weekend_gives_the_shares_the_page_states():
    """"The weekend gives 98.9 % within 1 mm and 100.0 % in auto: the DAQ's minute is 15 cycles out of 63,900
    (tests/sim/test_weekend.py)." - the seeded run prints these figures, and the cycles not in auto are the 15."""
    from helpers.weekend import weekend_run
    from qtsd.scenario import load_scenario

    said = re.search(r"The weekend gives ([\d.]+) % within 1 mm and ([\d.]+) % in auto: the DAQ's minute is (\d+) "
                     r"cycles out of ([\d,]+)", PAGE)
    assert said, "the sentence moved"
    weekend = ROOT / "config" / "scenarios" / "weekend.toml"
    after_first_hour = (load_scenario(weekend).duration_s - 3600.0) / Config().controller.period_s
    assert int(said.group(4).replace(",", "")) == after_first_hour
    printed, _ = weekend_run()  # `qtsd sim weekend.toml`, once a session (tests/helpers/weekend.py)
    shares = re.search(r"within 1 mm of the setpoint ([\d.]+)% of the time, in auto ([\d.]+)%", printed)
    assert shares and shares.groups() == (said.group(1), said.group(2)), printed[-400:]
    not_in_auto = [int(ln.split()[1]) for ln in printed.splitlines() if re.match(r"\s+\d+-\d+\s+\d+\s+\d+\s+\d+", ln)]
    assert sum(not_in_auto) == int(said.group(3)), printed[-800:]


def test_the_flipped_plant_s_figures_are_those_of_its_four_dry_runs(tmp_path):
    """"with either controller, with or without noise, the pumps hold 12.8-13.1 / 4.15-4.4 ml/s (no steady state
    had been confirmed), and over the whole run the levels stay between 67.5 and 121.1 mm, after the alarm between
    82.4 and 105.3 mm" and "the alarm comes 316 s into a dry run with either controller, with or without noise
    (γ measured 0.60/0.59 to 0.60/0.60" - the seeded dry runs of wrong-gain-sign.toml, rounded as the page rounds."""
    import numpy as np

    from qtsd.recording.reader import read_run
    from qtsd.scenario import load_scenario, parse_scenario
    from qtsd.sim.dry_run import run_scenario

    held_a, held_b, whole, after, raised_at, gammas = [], [], [], [], set(), set()
    for kind in ("mpc", "lqr"):
        for noise_m in (0.0, 0.0005):
            data = load_scenario(ROOT / "config" / "scenarios" / "wrong-gain-sign.toml").model_dump()
            data["plant"]["sensor_noise_std_m"] = noise_m
            log = tmp_path / f"{kind}-{noise_m}.mcap"
            run_scenario(parse_scenario(data), Config(), kind, log_path=log)
            run = read_run(log)
            (alarm,) = [e for e in run.events if e["kind"] == "alarm"
                        and e.get("data", {}).get("alarm") == "model_gain_mismatch"]
            raised_at.add(alarm["t_s"])
            gammas.add(re.search(r"gamma_a (\d\.\d\d), gamma_b (\d\.\d\d)", alarm["detail"]).groups())
            (held,) = {tuple(c["pump_flow_m3s"]) for c in run.cycles if c["t_s"] >= alarm["t_s"]}
            held_a.append(held[0] * 1e6)
            held_b.append(held[1] * 1e6)
            levels = np.array([p["levels_m"] for p in run.plant]) * 1e3
            t_s = np.array([p["t_s"] for p in run.plant])
            whole += [levels.min(), levels.max()]
            after += [levels[t_s >= alarm["t_s"]].min(), levels[t_s >= alarm["t_s"]].max()]
    said = re.search(r"the pumps hold ([\d.]+)-([\d.]+) / ([\d.]+)-([\d.]+) ml/s .*? levels stay between ([\d.]+) and "
                     r"([\d.]+) mm, after the alarm between ([\d.]+) and ([\d.]+) mm", PAGE)
    assert said, "the sentence moved"
    a_lo, a_hi, b_lo, b_hi, w_lo, w_hi, x_lo, x_hi = (float(g) for g in said.groups())
    assert (round(min(held_a), 1), round(max(held_a), 1)) == (a_lo, a_hi), held_a
    assert (round(min(held_b), 2), round(max(held_b), 1)) == (b_lo, b_hi), held_b
    assert (round(min(whole), 1), round(max(whole), 1)) == (w_lo, w_hi), whole
    assert (round(min(after), 1), round(max(after), 1)) == (x_lo, x_hi), after
    assert f"the alarm comes {raised_at.pop():.0f} s into a dry run" in PAGE and not raised_at
    shown = sorted(f"{a}/{b}" for a, b in gammas)
    assert f"(γ measured {shown[0]} to {shown[-1]};" in PAGE, shown
