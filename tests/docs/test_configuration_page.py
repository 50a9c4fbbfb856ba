"""Every rule of docs/configuration.md's "Rules across keys" (the hand-written part of the page; the per-key
bounds are generated from the code) refuses a configuration that breaks it: `qtsd check` exits with status 2
and one line that names the keys. One case per rule, each breaking that rule alone."""

from __future__ import annotations

from pathlib import Path

import pytest

from qtsd.cli.main import main

ROOT = Path(__file__).resolve().parents[2]
PAGE = (ROOT / "docs" / "configuration.md").read_text()
RULES = PAGE.split("## Rules across keys", 1)[1].split("`qtsd check` refuses", 1)[0]

# (the page's words, a TOML body that breaks that rule alone, words the one-line refusal must hold)
CASES = [
    ("`limits.level_min_m` < `limits.level_max_m`", "[limits]\nlevel_min_m = 0.15\nlevel_max_m = 0.12\n",
     ["level_min_m", "level_max_m"]),
    ("`limits.level_max_m` < `model.tank_height_m`", "[limits]\nlevel_max_m = 0.19\n[model]\ntank_height_m = 0.18\n",
     ["level_max_m", "tank_height_m"]),
    ("`limits.flow_min_m3s` < `limits.flow_max_m3s`", "[limits]\nflow_min_m3s = 9e-6\nflow_max_m3s = 8e-6\n",
     ["flow_min_m3s", "flow_max_m3s"]),
    ("each `model.outlet_areas_m2` smaller than its tank's `model.tank_areas_m2`",
     "[model]\noutlet_areas_m2 = [0.004, 1.6e-5, 2.1e-6, 6.2e-6]\n", ["outlet_areas_m2", "tank_areas_m2"]),
    ("`controller.control_horizon` ≤ `controller.horizon`", "[controller]\nhorizon = 10\ncontrol_horizon = 11\n",
     ["control_horizon", "horizon"]),
    ("`controller.target_priority` names `\"h2\"` and `\"h4\"` at most once each",
     "[controller]\ntarget_priority = [\"h2\", \"h2\"]\n", ["target_priority"]),
    ("`observer.poles` inside the unit circle", "[observer]\ndesign = \"poles\"\n"
     "poles = [0.9, 0.9, 0.9, 0.9, 1.2, 0.9, 0.9, 0.9]\n", ["poles"]),
    ("`observer.disturbance_matrix` and `observer.output_disturbance_matrix` at most 8 × 8",
     "[observer]\ndisturbance_matrix = [" + ", ".join(["[" + ", ".join(["0.0"] * 9) + "]"] * 4) + "]\n",
     ["disturbance_matrix"]),
    ("`sensors.level_at_4ma_m` < `sensors.level_at_20ma_m` per channel",
     "[sensors]\nlevel_at_4ma_m = [0.0, 0.3, 0.0, 0.0]\n", ["level_at_20ma_m", "level_at_4ma_m"]),
    ("a `sensors.level_polynomial_ma_to_m` must rise over 3.8-20.5 mA",
     "[sensors]\nlevel_polynomial_ma_to_m = [[0.3, -0.01], [], [], []]\n", ["level_polynomial_ma_to_m"]),
    ("`pumps.output_min_v` < `pumps.output_max_v`", "[pumps]\noutput_min_v = 4.0\noutput_max_v = 3.0\n",
     ["output_min_v", "output_max_v"]),
    ("`pumps.zero_flow_voltage_v` below `output_max_v`", "[pumps]\nzero_flow_voltage_v = [0.5, 5.5]\n",
     ["zero_flow_voltage_v", "output_max_v"]),
    ("each pump at `pumps.output_max_v` must give at least `limits.flow_min_m3s`",
     "[pumps]\nzero_flow_voltage_v = [4.9, 0.5]\n", ["flow_min_m3s"]),
    ("`safety.trip_level_m` between `limits.level_max_m` and `model.tank_height_m`",
     "[safety]\ntrip_level_m = [0.185, 0.195, 0.195, 0.195]\nhigh_alarm_m = [0.18, 0.19, 0.19, 0.19]\n",
     ["trip_level_m", "level_max_m"]),
    ("per tank `safety.low_alarm_m` < `safety.high_alarm_m` ≤ `safety.trip_level_m`",
     "[safety]\nhigh_alarm_m = [0.19, 0.196, 0.19, 0.19]\n", ["high_alarm_m", "trip_level_m"]),
    ("per tank `safety.low_alarm_m` < `safety.high_alarm_m`", "[safety]\nlow_alarm_m = [0.015, 0.19, 0.015, 0.015]\n",
     ["low_alarm_m", "high_alarm_m"]),
    ("`safety.safe_flows_m3s` 0 or within the flow limits", "[safety]\nsafe_flows_m3s = [1e-6, 0.0]\n",
     ["safe_flows_m3s"]),
    ("`safety.stall_s` at most `controller.period_s`", "[safety]\nstall_s = 5.0\n", ["stall_s", "period_s"]),
    ("`safety.reopen_backoff_s` first ≤ longest", "[safety]\nreopen_backoff_s = [30.0, 10.0]\n",
     ["reopen_backoff_s"]),
    ("`service.initial_setpoint_m` a steady state within the level and flow limits",
     "[service]\ninitial_setpoint_m = [0.18, 0.02]\n", ["initial_setpoint_m"]),
    ("`driver.adc_range_v` (sim) low < high", "[driver]\nkind = \"sim\"\nadc_range_v = [5.0, 0.0]\n",
     ["adc_range_v"]),
    ("`driver.safe_output_v` (adam) within `pumps.output_min_v` to `pumps.output_max_v`",
     "[driver]\nkind = \"adam\"\nsafe_output_v = [0.0, 7.0]\n[pumps]\noutput_max_v = 5.0\n", ["safe_output_v"]),
]


def test_every_rule_of_the_page_has_its_case():
    words = " ".join(RULES.split())
    for said, _, _ in CASES:
        assert said in words, f"the page no longer says {said!r}"
    assert RULES.count("\n- ") == 9  # the nine bullets the cases above cover


@pytest.mark.parametrize("said, body, named", CASES, ids=[c[0][:40] for c in CASES])
def test_a_configuration_that_breaks_a_rule_is_refused_in_one_line_naming_its_keys(said, body, named, tmp_path,
                                                                                   capsys):
    """docs/configuration.md, "Rules across keys": each rule refuses a configuration that breaks it, and "An error
    in a file prints one line that names the key, the value and the rule it broke [...] and the command exits with
    status 2"."""
    path = tmp_path / "broken.toml"
    path.write_text(body)
    assert main(["check", str(path)]) == 2, said
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "Traceback" not in err, err
    for word in named:
        assert word in err, (said, err)
