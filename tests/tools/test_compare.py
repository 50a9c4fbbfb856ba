"""`qtsd compare` (issue 12): honest figures, the paper's LQR with its demand beyond the flow limits, and the
disturbance models side by side.

The LQR's figures are the issue's, measured by its reviewer on the shipped
Table II scenario with the clamp taken out: "its demand reaches 43 ml/s
against the 13.85 ml/s limit in 21 of 375 cycles" (the paper's Fig. 8(b)
shows the same violation; its flow limits are eq. (12)).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from qtsd.cli.main import main
from qtsd.config import Config
from qtsd.sim.dry_run import run_scenario
from qtsd.scenario import load_scenario

SCENARIOS = Path(__file__).resolve().parents[2] / "config" / "scenarios"
SHORT = """duration_s = 300.0
seed = 1
[plant]
gamma_a = 0.40
gamma_b = 0.35
initial_levels_m = [0.06, 0.05, 0.05, 0.04]
sensor_noise_std_m = 0.0005
[[setpoint]]
at_s = 0.0
h2_m = 0.0935
h4_m = 0.0675
"""


def test_the_lqr_demands_beyond_the_flow_limits_as_in_fig_8b_while_the_pumps_get_the_clamped_flows():
    config = Config()
    run = run_scenario(load_scenario(SCENARIOS / "paper-table2.toml"), config, "lqr")
    lo, hi = config.limits.flow_min_m3s, config.limits.flow_max_m3s
    assert run.cycles == 375
    assert 15 <= run.demand_violations <= 30  # the issue: 21 of 375
    assert 40e-6 <= run.worst_demand_m3s <= 46e-6  # the issue: 43 ml/s
    # The pumps never left the limits: they got the demand clamped.
    assert run.worst_flow_violation_m3s == 0.0
    np.testing.assert_allclose(run.flows_m3s, np.clip(run.demand_flows_m3s, lo, hi), rtol=0, atol=1e-15)
    # The MPC plans within the limits: its demand is what the pumps get.
    mpc = run_scenario(load_scenario(SCENARIOS / "paper-table2.toml"), config, "mpc")
    assert mpc.demand_violations == 0 and np.isnan(mpc.worst_demand_m3s)


def _table_rows(md: str) -> list[list[str]]:
    return [[c.strip() for c in line.strip("|").split("|")] for line in md.splitlines()
            if line.startswith("| ") and not line.startswith("| controller")]


@pytest.mark.slow
def test_compare_prints_signed_offsets_ripple_and_the_demand_per_model(tmp_path, capsys):
    scenario = tmp_path / "short.toml"
    scenario.write_text(SHORT)
    out = tmp_path / "out"
    assert main(["compare", str(scenario), "--out", str(out), "--disturbance-models", "state,output"]) == 0
    md = (out / "comparison.md").read_text()
    assert md in capsys.readouterr().out
    assert (out / "comparison.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    header = md.splitlines()[0]
    for column in ("offset h2 [mm]", "measured offset h2/h4 [mm]", "ripple h2/h4 [mm]",
                   "demand outside the flow limits [cycles]", "worst demand [ml/s]"):
        assert column in header
    rows = {r[0]: r for r in _table_rows(md)}
    assert list(rows) == ["mpc (state)", "mpc (output)", "lqr"]
    columns = [c.strip() for c in header.strip("|").split("|")]
    demand = columns.index("demand outside the flow limits [cycles]")
    assert rows["mpc (state)"][demand] == "0 of 75"
    assert int(rows["lqr"][demand].split()[0]) > 0
    assert float(rows["lqr"][columns.index("worst demand [ml/s]")]) > 13.85
    # The offsets carry their sign (a + or a -), the paper's Table II figure.
    assert all(re.fullmatch(r"[+-]\d+\.\d{3}", r[columns.index("offset h2 [mm]")]) for r in rows.values())


def test_the_printed_offset_and_ripple_are_the_signed_mean_and_std_of_the_true_level(tmp_path):
    """Recomputed from the run's own trajectory of the true level, over the segment's last 100 s."""
    from qtsd.tools.compare import LabelledRun, markdown_table, with_disturbance_model

    scenario = tmp_path / "short.toml"
    scenario.write_text(SHORT)
    config = with_disturbance_model(Config(), "input")
    runs = [LabelledRun(kind, run_scenario(load_scenario(scenario), config, kind)) for kind in ("mpc", "lqr")]
    md = markdown_table(runs)
    columns = [c.strip() for c in md.splitlines()[0].strip("|").split("|")]
    for run, row in zip(runs, _table_rows(md)):
        r = run.summary
        last = r.times_s >= 300.0 - 100.0
        h2 = r.true_levels_m[last, 1]
        assert float(row[columns.index("offset h2 [mm]")]) == pytest.approx((h2 - 0.0935).mean() * 1e3, abs=6e-4)
        ripple = float(row[columns.index("ripple h2/h4 [mm]")].split("/")[0])
        assert ripple == pytest.approx(h2.std() * 1e3, abs=6e-4)


@pytest.mark.parametrize("value", ["state,bogus", "", "input,input", "mixed"])
def test_a_bad_disturbance_model_list_is_one_line(tmp_path, capsys, value):
    status = main(["compare", str(SCENARIOS / "paper-table2.toml"), "--out", str(tmp_path / "o"),
                   "--disturbance-models", value])
    err = capsys.readouterr().err.strip().splitlines()
    assert status == 2 and len(err) == 1 and "--disturbance-models" in err[0], err
    assert not (tmp_path / "o").exists()


def test_sim_of_the_lqr_says_how_often_its_demand_left_the_flow_limits(tmp_path, capsys):
    scenario = tmp_path / "short.toml"
    scenario.write_text(SHORT)
    assert main(["sim", str(scenario), "--controller", "lqr"]) == 0
    out = capsys.readouterr().out
    found = re.search(r"demand before the clamp left the flow limits in (\d+) cycles \(worst ([0-9.]+) ml/s\)", out)
    assert found and int(found.group(1)) > 0 and float(found.group(2)) > 13.85
    assert main(["sim", str(scenario)]) == 0  # the MPC plans within the limits: no such line
    assert "demand before the clamp" not in capsys.readouterr().out


@pytest.mark.slow
def test_no_legend_of_the_comparison_hides_a_trace(tmp_path):
    # The Table II scenario: the LQR's demand lines beyond the flow limits add legend entries of their own.
    from helpers.figures import hidden_points, legends
    from qtsd.tools.compare import compare, plot_runs

    runs = compare(SCENARIOS / "paper-table2.toml", None, tmp_path / "out")
    fig = plot_runs(runs, Config().limits)
    assert len(legends(fig)) == 3  # one a row, beside its last panel
    labels = [t.get_text() for t in fig.axes[-1].get_legend().get_texts()]
    assert "pump A demand before the clamp" in labels  # the LQR's entries, though only its column has them
    assert hidden_points(fig) == []


@pytest.mark.slow
def test_compare_runs_adaptation_off_and_adopt_side_by_side_with_the_adoptions_in_table_and_figure(tmp_path, capsys):
    # The Table II experiment (plant 0.40/0.35, model 0.25/0.25): docs/adaptation.md's measured table, seed 1.
    out = tmp_path / "out"
    assert main(["compare", str(SCENARIOS / "paper-table2.toml"), "--out", str(out), "--adaptation", "off,adopt"]) == 0
    md = (out / "comparison.md").read_text()
    assert md in capsys.readouterr().out
    assert (out / "comparison.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    rows = _table_rows(md)
    assert [r[0] for r in rows] == ["mpc (adaptation off)"] * 2 + ["mpc (adaptation adopt)"] * 2 + ["lqr"] * 2
    columns = [c.strip() for c in md.splitlines()[0].strip("|").split("|")]
    iae = [columns.index("IAE h2 [mm s]"), columns.index("IAE h4 [mm s]")]
    off, adopt = rows[1], rows[3]  # the second segment, after the adoption
    assert all(float(adopt[i]) < float(off[i]) for i in iae), (off, adopt)
    said = re.search(r"^mpc \(adaptation adopt\): (\d+) adoption\(s\), the model ran on the new split from (\d+) s "
                     r"\(gamma_a (0\.\d+), gamma_b (0\.\d+)\)", md, re.M)
    assert said and int(said.group(2)) <= 600, md
    assert abs(float(said.group(3)) - 0.40) < 0.02 and abs(float(said.group(4)) - 0.35) < 0.02
    assert "mpc (adaptation off): nothing adopted" not in md  # off estimates nothing: no line for it


@pytest.mark.parametrize("value", ["off,bogus", "", "adopt,adopt", "on"])
def test_a_bad_adaptation_list_is_one_line(tmp_path, capsys, value):
    status = main(["compare", str(SCENARIOS / "paper-table2.toml"), "--out", str(tmp_path / "o"),
                   "--adaptation", value])
    err = capsys.readouterr().err.strip().splitlines()
    assert status == 2 and len(err) == 1 and "--adaptation" in err[0] and "off, advise, adopt" in err[0], err
    assert not (tmp_path / "o").exists()


def test_the_figure_marks_each_adoption_in_the_adopting_column_only():
    from qtsd.tools.compare import LabelledRun, plot_runs

    run = run_scenario(load_scenario(SCENARIOS / "paper-table2.toml"), Config(), "mpc")
    runs = [LabelledRun("mpc (adaptation off)", run), LabelledRun("mpc (adaptation adopt)", run, [], "adopt",
                                                                   [(304.0, (0.4, 0.35))])]
    fig = plot_runs(runs, Config().limits)
    marked = [[line.get_xdata()[0] for line in ax.get_lines() if line.get_label() == "model adopted a split"]
              for ax in fig.axes if ax.get_title().startswith("MPC")]
    assert marked == [[], [304.0]] * 3  # row by row: the off column, then the adopting one
