"""`qtsd identify --online LOG`: the online split estimator's trace over a log.

The log is a dry run of the paper's Table II experiment (config/scenarios/paper-table2.toml: plant
gammas 0.40/0.35, the model's 0.25/0.25, 0.5 mm noise), once with adaptation off (any run can be
traced) and once with advise, whose records hold what the controller itself estimated.
"""

from __future__ import annotations

import re

import pytest

from qtsd.cli.main import main
from qtsd.config import parse_config
from qtsd.recording.reader import read_run
from qtsd.scenario import load_scenario
from qtsd.sim.dry_run import run_scenario

TRUE_GAMMA = (0.40, 0.35)
LINE = re.compile(r"\s+(\d+) s  gamma_a ([0-9.]+) \+- ([0-9.]+)  gamma_b ([0-9.]+) \+- ([0-9.]+)  "
                  r"excitation ([0-9.]+)/([0-9.]+) mm  (confident|wide)$")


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
    # a quiet stretch says so, and the last line is the advice of the last informative window
    assert any("not informative" in line for line in lines[1:-1])
    assert "the model keeps gamma_a 0.250" in lines[-1] or "adoption would change" in lines[-1]


def test_the_trace_is_what_the_controller_estimated_in_the_run(logs, capsys):
    lines = _trace(capsys, logs["advise"])
    traced = [(int(m[1]), float(m[2]), float(m[4])) for m in map(LINE.match, lines) if m]
    run = read_run(logs["advise"])
    # the controller fits a window between cycles, after its sample's cycle: the next record has it
    period = run.config.controller.period_s
    logged = {int(c["t_s"] - period): tuple(c["split_estimate"]) for c in run.cycles if "split_estimate" in c}
    assert len(traced) >= 10
    for t, ga, gb in traced:
        assert (ga, gb) == pytest.approx(logged[t], abs=5e-4), t


def test_a_file_that_is_no_log_gets_one_message(tmp_path, capsys):
    bad = tmp_path / "notes.mcap"
    bad.write_text("not a log\n")
    assert main(["identify", "--online", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "not an MCAP file" in err and "Traceback" not in err
