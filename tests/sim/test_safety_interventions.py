"""The safety layer's interventions, per segment, in `qtsd sim`, `qtsd compare` and a campaign's row (issue 19).

A researcher must see when the safety layer, not the controller, decided a result: the cycles not in
auto (the safe state), the high-high trips, the blind stops (trip_blind: a tank not seen for longer
than its blind-time budget) and the model_gain_mismatch alarms, counted in the segment where they
came on. The faults are the scenario format's (qtsd.scenario); what they make the safety layer do
is docs/safety.md's.
"""

from __future__ import annotations

import re

import pytest

from qtsd.campaign.worker import RUN_FIELDS, SEGMENT_FIELDS, summary_row
from qtsd.cli.main import main
from qtsd.config import Config
from qtsd.sim.dry_run import run_scenario
from qtsd.scenario import parse_scenario
from qtsd.tools.compare import LabelledRun, _draw_interventions, markdown_table
from qtsd.tools.plot import pyplot

PLANT = {"gamma_a": 0.40, "gamma_b": 0.35, "initial_levels_m": [0.115, 0.10, 0.10, 0.075],
         "sensor_noise_std_m": 0.0005}
SETPOINTS = [{"at_s": 0.0, "h2_m": 0.100, "h4_m": 0.075}, {"at_s": 300.0, "h2_m": 0.100, "h4_m": 0.075}]
# Segment 1 quiet; in segment 2 the DAQ stops answering for 40 s (every level unknown: the safe state)
# and h4's transmitter is lost for 150 s, longer than T4's blind-time budget (a blind stop).
FAULTS = [{"kind": "daq_error", "at_s": 320.0, "duration_s": 40.0},
          {"kind": "sensor_open", "at_s": 400.0, "channel": 4, "duration_s": 150.0}]
DOC = {"duration_s": 600.0, "seed": 3, "plant": PLANT, "setpoint": SETPOINTS, "event": FAULTS}


def _toml(doc: dict) -> str:
    """The scenario as a TOML file, as a user writes one (flat tables and arrays of tables only)."""
    value = lambda v: repr(v) if not isinstance(v, str) else f'"{v}"'  # noqa: E731 (numbers, lists of numbers)
    lines = [f"{k} = {value(v)}" for k, v in doc.items() if not isinstance(v, (dict, list))]
    for k, v in doc.items():
        for table in ([v] if isinstance(v, dict) else v if isinstance(v, list) else []):
            lines.append(f"[{k}]" if isinstance(v, dict) else f"[[{k}]]")
            lines += [f"{a} = {value(b)}" for a, b in table.items()]
    return "\n".join(lines) + "\n"


@pytest.fixture(scope="module")
def runs():
    scenario = parse_scenario(DOC)
    return scenario, {kind: run_scenario(scenario, Config(), kind) for kind in ("mpc", "lqr")}


def test_each_segment_counts_what_the_safety_layer_decided_with_either_controller(runs):
    _, by_kind = runs
    for kind, r in by_kind.items():
        quiet, faulty = r.segments
        assert (quiet.cycles_not_auto, quiet.trips, quiet.blind_stops, quiet.gain_alarms) == (0, 0, 0, 0), kind
        assert not quiet.safety_intervened
        # the DAQ's 40 s are 10 cycles of 4 s in the safe state; a cycle or two more while it comes back
        assert 10 <= faulty.cycles_not_auto <= 12, kind
        assert faulty.blind_stops == 1 and faulty.trips == 0 and faulty.gain_alarms == 0, kind
        assert [name for _, name in r.interventions] == ["trip_blind:T4"], kind
        assert 400.0 < r.interventions[0][0] < 550.0  # while h4 was lost


def test_the_sim_summary_marks_the_segment_the_safety_layer_decided(tmp_path, capsys):
    path = tmp_path / "faults.toml"
    path.write_text(_toml(DOC))
    assert main(["sim", str(path)]) == 0
    out = capsys.readouterr().out
    rows = [line for line in out.splitlines() if re.match(r"^\s+\d+-\d+\s+\d+\s+\d+\s+\d+\s+\d+", line)]
    assert len(rows) == 2, out
    assert rows[0].split()[1:] == ["0", "0", "0", "0"] and "safety layer" not in rows[0]
    assert rows[1].split()[2:5] == ["0", "1", "0"] and "the safety layer intervened: the result is not the controller's alone" in rows[1]


def test_compare_shows_the_interventions_in_its_table_and_its_figure(runs):
    _, by_kind = runs
    labelled = [LabelledRun(kind, r) for kind, r in by_kind.items()]
    table = markdown_table(labelled)
    header = table.splitlines()[0]
    assert header.rstrip().endswith("| safety layer: not auto [cycles] / trips / blind stops / gain alarms |")
    for kind, r in by_kind.items():
        rows = [line for line in table.splitlines() if line.startswith(f"| {kind} |")]
        assert rows[0].rstrip().endswith("| 0 / 0 / 0 / 0 |")
        assert rows[1].rstrip().endswith(f"| **{r.segments[1].cycles_not_auto} / 0 / 1 / 0** |")
    assert "The safety layer, not the controller, decided these rows: mpc 300-600 s, lqr 300-600 s." in table
    plt = pyplot()
    fig, axes = plt.subplots(3, 1, squeeze=False)
    try:
        axes[0][0].set_title("MPC: tank T2")
        _draw_interventions(axes, 0, by_kind["mpc"])
        assert axes[0][0].get_title().endswith("safety layer intervened: trip_blind:T4")
        when = by_kind["mpc"].interventions[0][0]
        assert any(list(line.get_xdata()) == [when, when] for line in axes[2][0].get_lines())  # a line at the trip
        assert len(axes[1][0].patches) >= 1  # the cycles not in auto, shaded
    finally:
        plt.close(fig)


def test_a_campaign_row_has_the_interventions_per_segment_and_in_total(runs):
    scenario, by_kind = runs
    row = summary_row(by_kind["mpc"], scenario, Config())
    assert {"cycles_not_auto", "trips", "blind_stops", "gain_alarms"} <= set(RUN_FIELDS) & set(SEGMENT_FIELDS)
    assert (row["seg1_cycles_not_auto"], row["seg1_blind_stops"]) == (0, 0)
    assert row["seg2_blind_stops"] == row["blind_stops"] == 1 and row["cycles_not_auto"] == row["seg2_cycles_not_auto"] >= 10


def test_a_gain_alarm_is_counted_on_a_plant_whose_gain_has_the_other_sign():
    # gamma_a + gamma_b > 1: the steady-state gain's determinant has the opposite sign to the model's
    doc = {"duration_s": 900.0, "seed": 1, "plant": {**PLANT, "gamma_a": 0.6, "gamma_b": 0.6},
           "setpoint": SETPOINTS[:1]}
    r = run_scenario(parse_scenario(doc), Config(), "mpc")
    assert r.segments[0].gain_alarms == 1 and "model_gain_mismatch" in [n for _, n in r.interventions]
