"""`qtsd identify --online LOG`: the online split estimator's trace over a log.

The log is a dry run of the paper's Table II experiment (config/scenarios/paper-table2.toml: plant
gammas 0.40/0.35, the model's 0.25/0.25, 0.5 mm noise), once with adaptation off (any run can be
traced) and once with advise, whose records hold what the controller itself estimated. The plant's
outlets are the model's (a2 6.0, a4 6.7 mm^2): the estimator, as the controller's, estimates them too
(SplitEstimator(outlets=True)), so each informative line carries a2 and a4 with their intervals.
"""

from __future__ import annotations

import re

import pytest

from qtsd.cli.main import main
from qtsd.control.adaptation import SplitEstimate
from qtsd.config import parse_config
from qtsd.recording.reader import read_run
from qtsd.scenario import load_scenario
from qtsd.sim.dry_run import run_scenario

TRUE_GAMMA = (0.40, 0.35)
NUMBER = r"([0-9.]+)"
LINE = re.compile(rf"\s+(\d+) s  gamma_a {NUMBER} \+- {NUMBER}  gamma_b {NUMBER} \+- {NUMBER}  "
                  rf"a2 {NUMBER} \+- {NUMBER}  a4 {NUMBER} \+- {NUMBER} mm\^2  "
                  rf"excitation {NUMBER}/{NUMBER} mm  outflow {NUMBER}/{NUMBER} mm  (confident|wide)$")


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    scenario = load_scenario("config/scenarios/paper-table2.toml")
    paths = {}
    for mode in ("off", "advise"):
        paths[mode] = tmp_path_factory.mktemp(mode) / "run.mcap"
        run_scenario(scenario, parse_config({"model": {"adaptation": mode}}), log_path=paths[mode])
    return paths


def _trace(capsys, path) -> list[str]:
    assert main(["identify", "--online", str(path)]) == 0
    return capsys.readouterr().out.splitlines()


def test_one_line_per_window_with_time_ratios_intervals_and_excitation(logs, capsys):
    lines = _trace(capsys, logs["off"])
    assert "375 cycles" in lines[0] and "gamma_a 0.250, gamma_b 0.250" in lines[0]
    windows = [LINE.match(line) for line in lines[1:-1]]
    informative = [w for w in windows if w]
    assert len(windows) >= 20 and len(informative) >= 10
    times = [int(w[1]) for w in informative]
    assert times == sorted(times) and times[0] <= 600  # the first window within 600 s
    first = informative[0]
    assert abs(float(first[2]) - TRUE_GAMMA[0]) <= float(first[3])
    assert abs(float(first[4]) - TRUE_GAMMA[1]) <= float(first[5])
    # the outlets: the plant's a2 and a4 inside the first window's intervals, each interval a real one (positive,
    # narrower than the estimate)
    plant = load_scenario("config/scenarios/paper-table2.toml").plant
    true_a2, true_a4 = plant.outlet_areas_m2[1] * 1e6, plant.outlet_areas_m2[3] * 1e6
    assert abs(float(first[6]) - true_a2) <= float(first[7]) and abs(float(first[8]) - true_a4) <= float(first[9])
    assert all(0 < float(w[7]) < float(w[6]) and 0 < float(w[9]) < float(w[8]) for w in informative)
    # a quiet stretch says so, and the last line is the advice of the last informative window
    assert any("not informative" in line for line in lines[1:-1])
    assert "the model keeps gamma_a 0.250" in lines[-1] or "adoption would change" in lines[-1]


def test_the_trace_is_what_the_controller_estimated_in_the_run(logs, capsys):
    lines = _trace(capsys, logs["advise"])
    traced = [(int(m[1]), float(m[2]), float(m[4]), float(m[6]) * 1e-6, float(m[8]) * 1e-6)
              for m in map(LINE.match, lines) if m]
    run = read_run(logs["advise"])
    # the controller fits a window between cycles, after its sample's cycle: the next record has it
    period = run.config.controller.period_s
    logged = {int(c["t_s"] - period): (tuple(c["split_estimate"]), tuple(c["outlet_estimate_m2"]))
              for c in run.cycles if "split_estimate" in c}
    assert len(traced) >= 10
    for t, ga, gb, a2, a4 in traced:
        split, outlets = logged[t]
        assert (ga, gb) == pytest.approx(split, abs=5e-4), t
        assert (a2, a4) == pytest.approx(outlets, abs=5e-10), t  # the line's 3 decimals of mm^2


def test_a_fit_without_outlets_keeps_the_split_only_line():
    """An estimator without outlets (SplitEstimator(outlets=False)) has no a2, a4 to show: the line is the
    split's, with no outlet field standing empty."""
    from qtsd.identify.online import describe_fit

    fit = SplitEstimate(t_s=300.0, gamma_a=0.396, gamma_b=0.351, half_width_a=0.005, half_width_b=0.008,
                        excitation_m=(0.0222, 0.0129), samples=75)
    line = describe_fit(fit)
    assert line == "     300 s  gamma_a 0.396 +- 0.005  gamma_b 0.351 +- 0.008  excitation 22.2/12.9 mm  confident"
    assert "a2" not in line and "outflow" not in line and not LINE.match(line)
    with_outlets = SplitEstimate(**{**fit.__dict__, "outlet_areas_m2": (6.042e-6, 6.657e-6),
                                    "outlet_half_widths_m2": (0.053e-6, 0.060e-6),
                                    "outlet_excitation_m": (0.0171, 0.0168)})
    assert LINE.match(describe_fit(with_outlets)).groups()[5:9] == ("6.042", "0.053", "6.657", "0.060")


def test_a_file_that_is_no_log_gets_one_message(tmp_path, capsys):
    bad = tmp_path / "notes.mcap"
    bad.write_text("not a log\n")
    assert main(["identify", "--online", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "not an MCAP file" in err and "Traceback" not in err


def test_a_window_that_is_not_informative_names_the_floor_each_figure_missed():
    """The pumps' excitation is held to 2 mm and the outflows' to 1 mm (qtsd/control/adaptation.py): a window
    whose pumps moved 3 mm but whose outflow through a4 moved 0.4 mm is not informative because of a4, and the
    line must not say the 3 mm were below 2 mm."""
    from qtsd.identify.online import describe_fit

    fit = SplitEstimate(t_s=600.0, gamma_a=0.4, gamma_b=0.35, half_width_a=0.01, half_width_b=0.01,
                        excitation_m=(3e-3, 3.2e-3), samples=75, outlet_areas_m2=(6e-6, 6.7e-6),
                        outlet_half_widths_m2=(1e-7, 1e-7), outlet_excitation_m=(1.5e-3, 0.4e-3))
    line = describe_fit(fit)
    assert "not informative" in line
    assert "excitation 3.0/3.2 mm (pump A/B, floor 2 mm)" in line
    assert "outflow 1.5/0.4 mm (a2/a4, floor 1 mm)" in line
