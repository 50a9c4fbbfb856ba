"""qtsd.logs: a log file or a rotated directory read back as one run; torn and bad files."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest
from mcap.writer import Writer

from qtsd.config import Config
from qtsd.errors import QtsdError
from qtsd.logs import read_run
from qtsd.recorder import Recorder
from qtsd.scenario import load_scenario
from qtsd.simulate import run_scenario

ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = ROOT / "config" / "scenarios"


@pytest.fixture(scope="module")
def sensor_fault_log(tmp_path_factory):
    log = tmp_path_factory.mktemp("logs") / "faults.mcap"
    scenario = load_scenario(SCENARIOS / "sensor-faults.toml")
    summary = run_scenario(scenario, Config(), "mpc", log)
    return log, scenario, summary


def test_a_dry_run_log_reads_back_whole(sensor_fault_log):
    log, scenario, summary = sensor_fault_log
    run = read_run(log)
    # one cycle every period over the scenario, and the true plant beside each
    assert len(run.cycles) == len(run.plant) == int(scenario.duration_s / 4.0) == summary.cycles
    assert [c["t_s"] for c in run.cycles] == pytest.approx([4.0 * k for k in range(summary.cycles)])
    assert run.events[0]["kind"] == "start" and run.events[-1]["kind"] == "stop"
    # every scenario event is in the log once, when it took effect
    assert sorted(e["kind"] for e in run.events if e["kind"] in {x.kind for x in scenario.event}) == \
        sorted(x.kind for x in scenario.event)
    assert run.config == Config()
    assert run.controller == "mpc"
    assert not run.truncated and run.files == [log]
    # the flows the summary saw are the ones the log holds
    assert [c["pump_flow_m3s"] for c in run.cycles] == summary.flows_m3s.tolist()


def test_null_in_the_log_is_nan_again(sensor_fault_log):
    log, scenario, _ = sensor_fault_log
    run = read_run(log)
    # the open loop of sensor-faults.toml reads 0 mA: that channel's level is unknown for its duration
    opened = next(e for e in scenario.event if e.kind == "sensor_open")
    during = [c for c in run.cycles if opened.at_s <= c["t_s"] < opened.at_s + opened.duration_s]
    assert during and all(math.isnan(c["levels_m"][opened.channel - 1]) for c in during)
    before = [c for c in run.cycles if c["t_s"] < opened.at_s]
    assert all(not math.isnan(v) for c in before for v in c["levels_m"])


def _committed_log(path: Path, cycles: int) -> None:
    with Recorder(path, 1_700_000_000_000_000_000, {"config": Config().model_dump_json()}) as rec:
        for k in range(cycles):
            rec.write("/qtsd/cycle", 4.0 * k, {"t_s": 4.0 * k, "levels_m": [0.1, 0.1, 0.1, math.nan],
                                                "setpoint_m": [0.1, 0.1], "pump_flow_m3s": [8e-6, 7e-6],
                                                "mode": "auto", "qp_status": "solved", "compute_s": 1e-3})
            rec.commit()


def test_a_torn_file_reads_to_its_last_whole_cycle(tmp_path):
    whole = tmp_path / "whole.mcap"
    _committed_log(whole, 50)
    data = whole.read_bytes()
    torn = tmp_path / "torn.mcap"
    torn.write_bytes(data[: len(data) // 2])  # what a power cut without fsync can leave
    run = read_run(torn)
    assert run.truncated
    assert 0 < len(run.cycles) < 50
    # what is left is the exact prefix of the run, no cycle garbled
    assert run.cycles == read_run(whole).cycles[: len(run.cycles)]


def _write(path: Path, data: bytes) -> Path:
    path.write_bytes(data)
    return path


@pytest.mark.parametrize("content, words", [
    (b"", "not an MCAP file"),
    (b"time,h1\n0,0.1\n", "not an MCAP file"),
])
def test_a_file_that_is_not_mcap_is_one_error_naming_it(tmp_path, content, words):
    bad = _write(tmp_path / "bad.mcap", content)
    with pytest.raises(QtsdError, match=words) as e:
        read_run(bad)
    assert str(bad) in str(e.value)


def test_an_mcap_file_of_another_program_is_refused(tmp_path):
    other = tmp_path / "other.mcap"
    with open(other, "wb") as f:
        w = Writer(f)
        w.start()
        w.finish()
    with pytest.raises(QtsdError, match="not a qtsd log"):
        read_run(other)


def test_a_recorded_configuration_that_is_not_valid_is_refused(tmp_path):
    log = tmp_path / "odd.mcap"
    with Recorder(log, 0, {"config": json.dumps({"controller": {"period_s": -4}})}):
        pass
    with pytest.raises(QtsdError, match="period_s"):
        read_run(log)


def test_missing_paths_and_empty_directories(tmp_path):
    with pytest.raises(QtsdError, match="no such file"):
        read_run(tmp_path / "nothing.mcap")
    with pytest.raises(QtsdError, match="no .mcap files"):
        read_run(tmp_path)
