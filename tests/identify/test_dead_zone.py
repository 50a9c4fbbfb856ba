"""Identification, and the stopped pumps, on a rig whose pumps' dead zones are not the configured ones.

Issue 22: with a true dead zone of 0.45 V (pump A) and 0.55 V (pump B) against the configured
0.5/0.5 V, a pump "stopped" at 0.5 V still delivered k (0.5 - 0.45) = 2e-7 m^3/s, and every 95 %
interval of a1, a2, a4 and pump B's V0 excluded the truth. A stopped pump is now driven at 0 V
(qtsd.plant.signals.volts_for_flow). Expected values are the scenario's truth; the unmodelled
inflow is that of pump A at 0.5 V into the tanks it feeds.
"""

from pathlib import Path

import pytest

from qtsd.cli.main import main
from qtsd.config import Config, parse_config
from qtsd.identify import identify, rehearse
from qtsd.recording.reader import read_run
from qtsd.sim.dry_run import run_scenario
from qtsd.scenario import parse_scenario
from qtsd.tools.replay import replay

ROOT = Path(__file__).resolve().parents[2]
OLD_LOG = ROOT / "tests" / "data" / "qtsd-0.1.0-drill.mcap"  # written by qtsd 0.1.0: see tests/data/README.md
ALL = ["drain-a2", "drain-a4", "wall-a1", "wall-a3", "pump-a", "pump-b", "steady-states"]
TRUE_V0_V = [0.45, 0.55]  # against the configured [0.5, 0.5]
# The Table II plant (the scenario's defaults: what `qtsd rehearse` runs without --scenario) with those pumps.
TRUTH = {"a1": 8.5e-6, "a2": 6.0e-6, "a3": 8.5e-6, "a4": 6.7e-6, "gamma_a": 0.25, "gamma_b": 0.25,
         "flow_per_volt_A": 4e-6, "flow_per_volt_B": 4e-6,
         "zero_flow_voltage_A": TRUE_V0_V[0], "zero_flow_voltage_B": TRUE_V0_V[1]}
SEEDS = (1, 2, 3, 4)


def dead_zone_rig(seed: int, noise_m: float = 0.0005):
    return parse_scenario({"seed": seed, "plant": {"pump_zero_flow_voltage_v": TRUE_V0_V,
                                                   "sensor_noise_std_m": noise_m}})


def rehearse_all(d: Path, seed: int, config: Config, kinds=ALL) -> list[Path]:
    paths = []
    for n, kind in enumerate(kinds):  # a different noise stream for each experiment
        path = d / f"{kind}-{seed}.mcap"
        rehearse(kind, path, dead_zone_rig(100 * seed + n), config)
        paths.append(path)
    return paths


@pytest.mark.slow  # 28 rehearsals: 65-95 s on 2 shared cores (load 4-9)
def test_the_intervals_cover_the_truth_on_pumps_whose_dead_zones_differ_and_no_fit_complains(tmp_path):
    missed = []
    for seed in SEEDS:
        ident = identify(rehearse_all(tmp_path, seed, Config()))
        assert sorted(ident.results) == sorted(TRUTH)
        for name, r in ident.results.items():
            lo, hi = r.estimate.interval
            if not lo <= TRUTH[name] <= hi:
                missed.append((seed, name))
        # the rig now matches the model the fits use (a stopped pump gives nothing): nothing to say
        assert ident.notes == [], ident.notes
    # 95 % intervals: 2 of the 40 miss on average, and 6 or more with a chance of 1.4 % (binomial). Before
    # the pumps stopped at 0 V, 20 of these 40 missed: a1, a2, a4 and pump B's V0 in every seed.
    assert len(missed) <= 5, missed
    by_name = [name for _, name in missed]
    assert all(by_name.count(name) <= 1 for name in by_name), missed  # no number is wrong seed after seed


@pytest.mark.slow  # 4 rehearsals and the CLI: about 20 s
def test_a_fit_whose_residuals_show_a_stopped_pump_delivering_says_so(tmp_path, capsys):
    # The DAQ's outputs go no lower than 0.5 V: a stop is 0.5 V, as every stop was before issue 22, and
    # pump A (dead zone 0.45 V) delivers 4e-6 * 0.05 = 2e-7 m^3/s, (1 - gamma_a) = 3/4 of it into T1,
    # so into the merged T1+T2 of drain-a2. (The wall test does not judge it: see fit_wall.)
    low = parse_config({"pumps": {"output_min_v": 0.5}})
    kinds = ["drain-a2", "wall-a1"]
    paths = rehearse_all(tmp_path, 1, low, kinds)
    assert main(["identify", *map(str, paths), "--out", str(tmp_path / "fit.toml")]) == 0
    notes = [line for line in capsys.readouterr().out.splitlines() if line.startswith("note: ")]
    assert len(notes) == 1, notes
    (note,) = notes
    assert f"{paths[0]} (drain-a2): the residuals show an unmodelled inflow of " in note
    assert "so a2 is biased" in note
    assert "the stopped pumps were driven at 0.5 V (A), 0.5 V (B), not 0 V" in note
    assert "repeat it with the pumps stopped at 0 V" in note
    flow = float(note.split("inflow of ")[1].split(" m^3/s")[0])
    assert 0.3 * 1.5e-7 < flow < 3 * 1.5e-7  # the order of pump A's 1.5e-7 m^3/s into T1
    assert (tmp_path / "fit.toml").read_text().count("# note: ") == 1
    # The same rig and noise with the pumps stopped at 0 V: the fits see nothing unmodelled.
    assert identify(rehearse_all(tmp_path, 1, Config(), kinds)).notes == []


def test_the_safe_state_drives_the_pumps_at_0_v_and_the_true_pumps_give_no_water(tmp_path):
    # Every level sensor open for 40 s: nothing measured, so the safety layer holds the safe state.
    events = [{"kind": "sensor_open", "at_s": 40.0, "channel": c, "duration_s": 40.0} for c in (1, 2, 3, 4)]
    scenario = parse_scenario({"duration_s": 120.0, "event": events,
                               "plant": {"pump_zero_flow_voltage_v": TRUE_V0_V}})
    run_scenario(scenario, Config(), log_path=tmp_path / "run.mcap")
    run = read_run(tmp_path / "run.mcap")
    safe = [c for c in run.cycles if c["mode"] == "safe"]
    assert len(safe) >= 5
    assert all(c["output_v"] == [0.0, 0.0] and c["pump_flow_m3s"] == [0.0, 0.0] for c in safe)
    # the simulated pumps' own flows (their true dead zones) while the outputs hold 0 V
    held = [s for s in run.plant if safe[0]["t_s"] < s["t_s"] <= safe[-1]["t_s"]]
    assert held and all(s["flow_m3s"] == [0.0, 0.0] for s in held)
    # and the auto cycles around it still drive the pumps through the calibration
    assert any(c["mode"] == "auto" and min(c["output_v"]) > 0.5 for c in run.cycles)


def test_replay_reproduces_a_0_1_0_log_stopped_at_0_5_v_and_a_log_stopped_at_0_v(tmp_path):
    # Replay tells the controller the flows the record says the pumps got (pump_flow_m3s), never volts:
    # 0 m^3/s whether the stop was written as 0.5 V (0.1.0) or as 0 V (now).
    old = read_run(OLD_LOG)
    assert any(c["mode"] == "safe" and c["output_v"] == [0.5, 0.5] for c in old.cycles)
    report = replay(old)
    assert report.reproduced and report.compared > 0
    events = [{"kind": "sensor_open", "at_s": 40.0, "channel": c, "duration_s": 40.0} for c in (1, 2, 3, 4)]
    run_scenario(parse_scenario({"duration_s": 120.0, "event": events}), Config(), log_path=tmp_path / "new.mcap")
    new = read_run(tmp_path / "new.mcap")
    assert any(c["mode"] == "safe" and c["output_v"] == [0.0, 0.0] for c in new.cycles)
    report = replay(new)
    assert report.reproduced and report.compared == sum(c["qp_status"] != "not_run" for c in new.cycles)
