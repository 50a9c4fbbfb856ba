"""qtsd replay and qtsd export on real logs: dry runs, a tampered log, a killed rotated run."""

from __future__ import annotations

import csv
import json
import math
import shutil
import time
from pathlib import Path

import pytest

from qtsd.cli.main import main
from qtsd.config import Config
from qtsd.recording.reader import read_run
from qtsd.recording.writer import Recorder
from qtsd.tools.replay import DETERMINISM_TOLERANCE_M3S, replay
from qtsd.scenario import load_scenario
from qtsd.sim.dry_run import run_scenario
from helpers import warm
from helpers.recorder_child import compactions_of, kill_after

ROOT = Path(__file__).resolve().parents[2]
SCENARIOS = ROOT / "config" / "scenarios"
ENV = {"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"}


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    d = tmp_path_factory.mktemp("logs")
    out = {}
    for name in ("sensor-faults", "paper-table2"):
        out[name] = d / f"{name}.mcap"
        run_scenario(load_scenario(SCENARIOS / f"{name}.toml"), Config(), "mpc", out[name])
    return out


@pytest.mark.slow
def test_replay_with_the_recorded_config_reproduces_every_command(logs, capsys):
    run = read_run(logs["sensor-faults"])
    report = replay(run)
    # the scenario's DAQ error fails every read for its duration: those cycles coast, the rest step
    daq = next(e for e in load_scenario(SCENARIOS / "sensor-faults.toml").event if e.kind == "daq_error")
    assert report.coasted == math.ceil(daq.duration_s / 4.0)
    assert report.compared == len(run.cycles) - report.coasted
    assert report.reproduced and max(report.max_abs_diff_m3s) <= DETERMINISM_TOLERANCE_M3S
    assert main(["replay", str(logs["sensor-faults"])]) == 0
    out = capsys.readouterr().out
    assert "determinism check: reproduced" in out and "max difference" in out


def _rewrite(src: Path, dst: Path, change) -> None:
    """Copy a log message by message, letting ``change`` edit the cycle records."""
    run = read_run(src)
    with Recorder(dst, run.start_epoch_ns, run.metadata) as rec:
        for topic, message in run.messages:
            rec.write(topic, message["t_s"], change(dict(message)) if topic == "/qtsd/cycle" else message)


@pytest.mark.slow
def test_a_command_that_the_controller_would_not_give_is_caught(logs, tmp_path, capsys):
    tampered = tmp_path / "tampered.mcap"

    def nudge(c):
        if c["t_s"] == 400.0:  # 2e-9 m^3/s: twice the tolerance, 0.002 ml/s
            c["controller_flows_m3s"] = [c["controller_flows_m3s"][0] + 2e-9, c["controller_flows_m3s"][1]]
        return c

    _rewrite(logs["paper-table2"], tampered, nudge)
    report = replay(read_run(tampered))
    assert report.differing_cycles == 1 and report.first_difference_s == 400.0
    # pump B as recorded: the log keeps flows to 1e-12 m^3/s and levels to 1e-10 m (docs/log.md, "Digits and details")
    assert report.max_abs_diff_m3s[0] == pytest.approx(2e-9, rel=1e-3) and report.max_abs_diff_m3s[1] < 1e-11
    assert main(["replay", str(tampered)]) == 1
    assert "NOT reproduced" in capsys.readouterr().out


@pytest.mark.slow
def test_another_config_reports_how_the_commands_differ(logs, tmp_path, capsys):
    run = read_run(logs["paper-table2"])
    recorded_max = max(c["controller_flows_m3s"][0] for c in run.cycles)
    assert recorded_max > 12e-6  # Table II's mismatch drives pump A hard
    narrower = tmp_path / "narrow.toml"
    narrower.write_text("[limits]\nflow_max_m3s = 10e-6\n")
    out_log = tmp_path / "replayed.mcap"
    assert main(["replay", str(logs["paper-table2"]), "--config", str(narrower), "--log", str(out_log)]) == 0
    text = capsys.readouterr().out
    assert "another configuration" in text and "pump A: max |difference|" in text
    replayed = read_run(out_log)
    # flow limits are hard: no replayed command passes the new 10 ml/s, so pump A differs by at least the rest
    assert max(c["controller_flows_m3s"][0] for c in replayed.cycles) <= 10e-6 + 1e-15
    report = replay(run, replayed.config)
    assert report.max_abs_diff_m3s[0] >= recorded_max - 10e-6 - 1e-15
    assert report.differing_cycles > 0 and not report.same_config
    # the replayed log keeps the recorded time line and measurements, with the new configuration
    assert replayed.config.limits.flow_max_m3s == 10e-6 and replayed.metadata["replay_of"] == str(logs["paper-table2"])
    assert [c["t_s"] for c in replayed.cycles] == [c["t_s"] for c in run.cycles]
    assert [c["levels_m"] for c in replayed.cycles] == [c["levels_m"] for c in run.cycles]
    # (to the 1e-12 m^3/s the log keeps of a flow: docs/log.md, "Digits and details")
    assert all(abs(logged - replayed_flow) <= 0.5e-12 for c, r in zip(replayed.cycles, report.replayed)
               for logged, replayed_flow in zip(c["controller_flows_m3s"], r["controller_flows_m3s"]))


@pytest.fixture(scope="module")
def killed_run(tmp_path_factory):
    """One run of the real loop (recorder_child.py sim: rotated every 200 s, the controller reset at cycle 60)
    SIGKILLed once it committed cycle 170: files started at 0, 200, 400 and 600 s. Made once for the tests
    that read it (each reads its own copy); returns (its log directory, the last cycle it said it committed)."""
    where = tmp_path_factory.mktemp("killed")
    last = kill_after("sim", where, 170, ENV)
    deadline = time.monotonic() + 60
    while compactions_of(where) and time.monotonic() < deadline:  # the closed files it was compacting
        time.sleep(0.05)
    return where, last


def _copy(killed_run, tmp_path: Path) -> tuple[Path, int]:
    where, last = killed_run
    shutil.copytree(where, tmp_path / "logs")
    return tmp_path / "logs", last


@pytest.mark.slow
def test_a_killed_rotated_run_of_the_real_loop_replays(killed_run, tmp_path, capsys):
    logs, last = _copy(killed_run, tmp_path)
    run = read_run(logs)
    assert run.truncated and len(run.files) >= 3
    assert len(run.cycles) >= last + 1
    assert [e["kind"] for e in run.events] == ["controller_reset"]
    report = replay(run)
    assert report.resets == 1 and report.compared == len(run.cycles)
    assert report.reproduced, report
    assert main(["replay", str(logs)]) == 0
    out = capsys.readouterr().out
    assert "writer was killed" in out and "reproduced" in out


@pytest.mark.slow
def test_any_part_of_a_rotated_run_replays_from_the_state_its_first_record_carries(killed_run, tmp_path, capsys):
    logs, _ = _copy(killed_run, tmp_path)  # files started at 0, 200, 400 and 600 s
    files = sorted(next(logs.glob("run-*")).glob("*.mcap"))
    assert len(files) >= 4
    for part in files[1:]:  # a later file on its own: its first step needed cycles it does not hold
        run = read_run(part)
        report = replay(run)
        assert report.started_from_s == run.cycles[0]["t_s"] > 0
        assert report.compared == len(run.cycles) - 1 and report.reproduced, report
        assert main(["replay", str(part)]) == 0
        assert "replayed from the state recorded at" in capsys.readouterr().out
    last_before = read_run(files[1]).cycles[-1]["t_s"]
    first_after = read_run(files[3]).cycles[0]["t_s"]
    missing = round((first_after - last_before) / 4.0) - 1
    files[0].unlink()  # retention deleted the first file
    files[2].unlink()  # and a file in the middle is lost (as a full disk or a corrupt chunk loses cycles)
    run = read_run(files[1].parent)
    report = replay(run)
    assert report.reproduced and report.started_from_s == run.cycles[0]["t_s"]
    assert [g[:3] for g in report.gaps] == [(last_before, first_after, missing)] and missing > 40
    assert "part 3 of the run is not in" in report.gaps[0][3]
    assert report.compared == len(run.cycles) - 2  # the two records that start the replay are not compared
    assert main(["replay", str(files[1].parent)]) == 0
    out = capsys.readouterr().out
    assert f"gap: {missing} cycles missing after t = {last_before:g} s" in out and "NOT" not in out


@pytest.mark.slow
def test_a_full_disk_gap_is_reported_as_a_gap_not_as_non_determinism(tmp_path, capsys):
    import subprocess
    import sys

    child = Path(__file__).resolve().parents[1] / "helpers" / "recorder_child.py"
    warm.run([sys.executable, str(child), "simfull", str(tmp_path), "25000"], env=ENV, check=True,
             stdout=subprocess.DEVNULL, timeout=120)
    run = read_run(tmp_path)
    assert len(run.cycles) < 150  # the disk was full for a while: cycles were dropped
    report = replay(run)
    (gap,) = report.gaps
    assert gap[2] == 150 - len(run.cycles) and "File too large" in gap[3]
    assert report.reproduced and report.compared == len(run.cycles) - 1, report
    assert main(["replay", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    assert f"gap: {gap[2]} cycles missing" in out and "NOT reproduced" not in out


@pytest.mark.slow
def test_cycle_numbers_the_daemon_skipped_are_no_gap(killed_run):
    # a late daemon skips the numbers of the periods it missed (service/loop.py), but its controller
    # stepped once per cycle: nothing is missing, and every command must still be compared
    run = read_run(killed_run[0])  # (the messages are changed in memory only)
    numbered = iter(range(10_000))
    run.messages = [(t, {**m, "cycle": (k := next(numbered)) + (3 if k >= 20 else 0)} if t == "/qtsd/cycle" else m)
                    for t, m in run.messages]
    run.cycles = [m for t, m in run.messages if t == "/qtsd/cycle"]
    report = replay(run)
    assert report.gaps == [] and report.compared == len(run.cycles) and report.reproduced, report


@pytest.mark.slow
def test_a_reset_left_out_of_the_replay_is_noticed(killed_run):
    # the same killed run, but the reset is taken out of the log: replay must then disagree after it
    run = read_run(killed_run[0])
    run.messages = [(t, {**m, "controller_reset": False} if t == "/qtsd/cycle" else m)
                    for t, m in run.messages if t != "/qtsd/event"]
    report = replay(run)
    assert report.differing_cycles > 0 and report.first_difference_s == 61 * 4.0


def test_export_writes_csvs_whose_rows_are_the_cycles(logs, tmp_path):
    out = tmp_path / "csv"
    assert main(["export", str(logs["sensor-faults"]), "--csv", str(out)]) == 0
    run = read_run(logs["sensor-faults"])
    with open(out / "cycle.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == len(run.cycles)
    for row, c in zip(rows, run.cycles):
        assert float(row["t_s"]) == c["t_s"]
        for i in range(4):
            v = c["levels_m"][i]
            assert row[f"levels_m_{i + 1}"] == "" if math.isnan(v) else float(row[f"levels_m_{i + 1}"]) == v
        assert [float(row["pump_flow_m3s_1"]), float(row["pump_flow_m3s_2"])] == c["pump_flow_m3s"]
        assert row["mode"] == c["mode"] and row["qp_status"] == c["qp_status"]
    assert any(row["levels_m_2"] == "" for row in rows)  # the open loop of channel 2
    with open(out / "event.csv", newline="") as f:
        assert [r["kind"] for r in csv.DictReader(f)] == [e["kind"] for e in run.events]
    with open(out / "sim_plant.csv", newline="") as f:
        assert sum(1 for _ in csv.DictReader(f)) == len(run.plant)
    meta = json.loads((out / "metadata.json").read_text())
    assert Config.model_validate(meta["config"]) == Config() and meta["controller"] == "mpc"
    assert meta["scenario"]["duration_s"] == 1600.0


@pytest.mark.parametrize("command", ["replay", "export"])
def test_a_bad_log_is_one_line_and_status_2(tmp_path, capsys, command):
    bad = tmp_path / "notes.mcap"
    bad.write_text("this is not a log\n")
    argv = [command, str(bad)] + (["--csv", str(tmp_path / "out")] if command == "export" else [])
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and str(bad) in err and "not an MCAP file" in err


@pytest.mark.slow
@pytest.mark.parametrize("name, kind", [("leak-and-valve", "mpc"), ("unreachable-setpoint", "mpc"),
                                        ("paper-table2", "lqr")])
def test_every_shipped_scenario_replays_exactly(tmp_path, name, kind):
    log = tmp_path / f"{name}-{kind}.mcap"
    run_scenario(load_scenario(SCENARIOS / f"{name}.toml"), Config(), kind, log)
    report = replay(read_run(log))
    assert report.controller == kind and report.compared == report.cycles
    assert report.reproduced, report


@pytest.mark.parametrize("model", ["input", "output", "mixed"])
def test_a_log_of_each_disturbance_model_reads_back_and_replays_exactly(tmp_path, model):
    """The recorded configuration of an input or output model carries the default disturbance_matrix
    (model_dump): before, reading it back refused it ("disturbance_matrix is for ... not 'output'"),
    so replay, export and plot refused every such log."""
    from qtsd.config import parse_config

    observer = {"disturbance_model": model}
    if model == "mixed":  # a state disturbance on the lower tanks, an output one on the upper levels
        observer.update(disturbance_matrix=[[0, 0], [1, 0], [0, 0], [0, 1]],
                        output_disturbance_matrix=[[1, 0], [0, 0], [0, 1], [0, 0]])
    log = tmp_path / f"{model}.mcap"
    run_scenario(load_scenario(SCENARIOS / "paper-table2.toml"), parse_config({"observer": observer}), "mpc", log)
    run = read_run(log)
    assert run.config.observer.disturbance_model == model
    report = replay(run)
    assert report.compared == report.cycles and report.reproduced, report


def test_an_input_or_output_model_still_refuses_a_disturbance_matrix_of_its_own():
    from qtsd.config import parse_config
    from qtsd.errors import ConfigError

    with pytest.raises(ConfigError, match="disturbance_matrix is for disturbance_model = 'state' or 'mixed', not 'output'"):
        parse_config({"observer": {"disturbance_model": "output", "disturbance_matrix": [[2, 0, 0, 0], [0, 1, 0, 0],
                                                                                         [0, 0, 1, 0], [0, 0, 0, 1]]}})
