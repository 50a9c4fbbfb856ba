"""qtsd.recording.reader: a log file or a rotated directory read back as one run; torn and bad files."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import Writer

from qtsd.config import Config
from qtsd.errors import QtsdError
from qtsd.runtime.events import payload, scenario_fields
from qtsd.recording.reader import read_run
from qtsd.recording.writer import Recorder
from qtsd.scenario import load_scenario
from qtsd.sim.dry_run import run_scenario
from helpers import warm

ROOT = Path(__file__).resolve().parents[2]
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
    # the flows the summary saw are the ones the log holds, to the 1e-12 m^3/s it keeps (docs/log.md)
    logged = np.array([c["pump_flow_m3s"] for c in run.cycles])
    assert logged.shape == summary.flows_m3s.shape and np.all(np.abs(logged - summary.flows_m3s) <= 0.5e-12 * (1 + 1e-9))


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
    (b"", "holds no cycles \\(empty"),  # issue 20: a killed file, not a foreign one (tests/recording/test_crash_windows.py)
    (b"time,h1\n0,0.1\n", "not an MCAP file"),
    (b"\x89MCAP", "holds no cycles \\(5 bytes, cut inside the MCAP magic"),
    (b"\x89MCAP1\r\n", "not an MCAP file"),  # another major version: not ours to read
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


# --- Both forms of the log (qtsd.recording.writer.LOG_FORMAT): 0.1.0's arrays holding null, and form 2 ---

OLD_LOG = ROOT / "tests" / "data" / "qtsd-0.1.0-drill.mcap"  # written by qtsd 0.1.0: see tests/data/README.md
TIMING = {"read_s", "write_s", "compute_s", "qp_solve_s"}  # wall-clock measurements: differ run to run


# What docs/log.md promises to round, and to how many decimal places: voltages to 1 uV, currents to
# 1 nA, target flows to 1e-12 m^3/s, timings to 1 us.
ROUNDED = {"raw_v": 6, "output_v": 6, "currents_a": 9, "target_flows_m3s": 12, "compute_s": 6, "qp_solve_s": 6,
           "start_error_s": 6, "cycle_s": 6, "between_cycles_s": 6, "read_s": 6, "write_s": 6,
           # levels to 0.1 nm and flows to 1e-12 m^3/s, what a replay reads among them (issue 21)
           **dict.fromkeys(("levels_m", "estimator_levels_m", "estimate_m", "disturbance_m", "output_disturbance_m",
                            "target_levels_m"), 10),
           **dict.fromkeys(("controller_flows_m3s", "demand_flows_m3s", "pump_flow_m3s", "previous_flows_m3s"), 12)}


def _within(new, old, tolerance: float) -> bool:
    if isinstance(old, list):
        return len(new) == len(old) and all(_within(n, o, tolerance) for n, o in zip(new, old))
    if isinstance(old, float) and math.isnan(old):
        return isinstance(new, float) and math.isnan(new)
    if old is None:  # (previous_flows_m3s: not known)
        return new is None
    return abs(new - old) <= tolerance * (1 + 1e-9)


def _comparable(x, drop=TIMING):
    if isinstance(x, float) and math.isnan(x):
        return "NaN"
    if isinstance(x, list):
        return [_comparable(v, drop) for v in x]
    if isinstance(x, dict):
        return {k: _comparable(v, drop) for k, v in x.items() if k not in drop}
    return x


def _cli(*args, cwd=None):
    import sys

    done = warm.run([sys.executable, "-m", "qtsd.cli", *map(str, args)], capture_output=True, text=True,
                          env={"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"}, cwd=cwd, timeout=300)
    return done.returncode, done.stdout, done.stderr


def test_the_same_run_in_either_form_reads_back_to_the_same_records(tmp_path):
    # The records of the 0.1.0 log, written again by today's recorder (form 2), must read back to the
    # very records form 1 reads back to, NaN and None included. (Re-running the scenario would compare
    # behaviour, which has changed since 0.1.0: the blind-time budget, safe_unconfirmed.)
    old_run = read_run(OLD_LOG)
    new = tmp_path / "new.mcap"
    with Recorder(new, old_run.start_epoch_ns, dict(old_run.metadata), detail=True) as recorder:
        for topic, message in old_run.messages:
            if topic == "/qtsd/event":
                recorder.event(message["t_s"], message["kind"], message["detail"])
            else:
                recorder.write(topic, message["t_s"], message)
    new_run = read_run(new)
    assert "log_format" not in old_run.metadata and new_run.metadata["log_format"] == "2"
    assert len(old_run.cycles) == len(new_run.cycles) == 60
    # every digit, but for the fields docs/log.md ("Digits and details") rounds: to within half their last place
    assert _comparable(new_run.cycles, drop=ROUNDED) == _comparable(old_run.cycles, drop=ROUNDED)
    for new_cycle, old_cycle in zip(new_run.cycles, old_run.cycles):
        for key, places in ROUNDED.items():
            if key in old_cycle:
                assert _within(new_cycle[key], old_cycle[key], 0.5 * 10.0 ** -places), key
    assert _comparable(new_run.plant, drop=()) == _comparable(old_run.plant, drop=())
    assert new_run.events == old_run.events
    # the scenario's events: 0.1.0 wrote their fields as JSON in the detail, which qtsd.runtime.events.payload reads
    scenario_kinds = set(scenario_fields())
    old_events = [json.loads(e["detail"]) for e in old_run.events if e["kind"] in scenario_kinds]
    assert len(old_events) == 4 and [payload(e) for e in new_run.events if e["kind"] in scenario_kinds] == old_events
    # and the unknowns are there: an open h2 loop, a DAQ that fails (no flows known the cycle after)
    assert any(math.isnan(c["levels_m"][1]) and not math.isnan(c["levels_m"][0]) for c in new_run.cycles)
    assert any(all(math.isnan(v) for v in c["levels_m"]) for c in new_run.cycles)
    # and the form-2 messages on disk leave the unknown keys out rather than writing null
    with open(new, "rb") as f:
        raw = [json.loads(m.data) for _, _, m in make_reader(f).iter_messages(topics=["/qtsd/cycle"])]
    assert any("h2" not in c["levels_m"] and "h1" in c["levels_m"] for c in raw)
    assert not any(v is None for c in raw for key in ("levels_m", "pump_flow_m3s") for v in c[key].values())


@pytest.mark.slow
def test_a_qtsd_0_1_0_log_still_replays_exports_and_plots(tmp_path):
    from mcap.reader import make_reader

    with open(OLD_LOG, "rb") as f:  # the official reader, on the raw messages: what replay must redo
        solved = sum(json.loads(m.data)["qp_status"] != "not_run"
                     for _, _, m in make_reader(f).iter_messages(topics=["/qtsd/cycle"]))
    code, out, err = _cli("replay", OLD_LOG)
    assert code == 0, err
    assert f"reproduced: {solved} of {solved} commands within 1e-09" in out
    code, out, err = _cli("export", OLD_LOG, "--csv", tmp_path / "csv")
    assert code == 0, err
    import csv

    with open(tmp_path / "csv" / "cycle.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 60
    open_loop = [r for r in rows if r["sensor_status_2"] == "failed" and r["sensor_status_1"] == "ok"]
    assert open_loop and all(r["levels_m_2"] == "" and r["levels_m_1"] != "" for r in open_loop)
    code, out, err = _cli("plot", OLD_LOG, "-o", tmp_path / "old.png")
    assert code == 0, err
    assert (tmp_path / "old.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_log_of_an_unknown_format_is_refused_by_name(tmp_path):
    from qtsd.recording.writer import Recorder as R

    log = tmp_path / "future.mcap"
    with R(log, 0, {"config": Config().model_dump_json()}) as rec:
        rec._writer.add_metadata("qtsd", {"config": Config().model_dump_json(), "log_format": "99"})
    with pytest.raises(QtsdError, match="log format '99'.*reads formats 1 to 2") as e:
        read_run(log)
    assert str(log) in str(e.value)


def test_every_unknown_value_is_left_out_and_comes_back_as_nan(tmp_path):
    from qtsd.recording.writer import encode, encode_cycle

    nan = math.nan
    record = {"t_s": 8.0, "levels_m": [0.1, nan, 0.1, 0.1], "setpoint_m": [0.1, 0.08], "mode": "safe",
              "qp_status": "not_run", "compute_s": 0.0, "pump_flow_m3s": [nan, nan], "output_v": [nan, 0.5],
              "estimate_m": [nan] * 4, "planned_flows_m3s": [[1e-5, nan], [1e-5, 6e-6]],
              "previous_flows_m3s": None, "fault": "write failed: x", "fallback": None, "qp_solve_s": nan}
    written, detail = encode_cycle(record)
    assert written["levels_m"] == {"h1": 0.1, "h3": 0.1, "h4": 0.1}
    assert written["pump_flow_m3s"] == {} and written["output_v"] == {"pump_b": 0.5}
    # the plan is a detail (docs/log.md): on /qtsd/cycle/detail, not in the cycle
    assert "planned_flows_m3s" not in written and encode("/qtsd/cycle", record) == written
    assert detail["planned_flows_m3s"] == [{"pump_a": 1e-5}, {"pump_a": 1e-5, "pump_b": 6e-6}]
    assert "fallback" not in written and "qp_solve_s" not in written
    assert written["previous_flows_m3s"] == {}  # unknown, not absent: a replay tells the controller so
    log = tmp_path / "nan.mcap"
    with Recorder(log, 0, {"config": Config().model_dump_json()}, detail=True) as rec:
        rec.write("/qtsd/cycle", 8.0, record)
    (back,) = read_run(log).cycles
    # the record as it was, but for the unknown qp_solve_s: left out, not made up
    assert _comparable(back, ()) == _comparable({k: v for k, v in record.items() if k != "qp_solve_s"}, ())
    with pytest.raises(ValueError, match="infinity"):
        encode("/qtsd/cycle", {**record, "levels_m": [0.1, math.inf, 0.1, 0.1]})
    # a list of numbers that is no per-tank or per-pump vector cannot leave a value out: refused
    with pytest.raises(ValueError, match="JSON cannot hold"):
        encode("/qtsd/cycle", {**record, "new_field_m": [0.1, nan]})


def test_the_details_are_off_by_default_and_with_recorder_detail_come_back_into_their_cycle(tmp_path):
    # docs/log.md ("Digits and details"): the plan and the loop currents go to /qtsd/cycle/detail only with
    # recorder.detail = true; the reader folds them back into the cycle of the same t_s; /qtsd/cycle is the same.
    from drivers.sim import SimDriver
    from qtsd.control import build_controller
    from qtsd.runtime.clock import VirtualClock
    from qtsd.runtime.cycle import ControlCycle
    from qtsd.scenario import DEFAULT_SCENARIO

    config = Config()
    clock = VirtualClock(config.controller.period_s)
    driver = SimDriver(DEFAULT_SCENARIO, config, clock)
    driver.open()
    cycle = ControlCycle(config, driver, build_controller(config))
    records = []
    for k in range(5):
        clock.t_s = 4.0 * k
        records.append(cycle.run(clock.t_s, (0.0935, 0.0675)).record)
    metadata = {"config": config.model_dump_json()}
    for detail in (False, True):
        with Recorder(tmp_path / f"{detail}.mcap", 0, metadata, detail=detail) as rec:
            for r in records:
                rec.write("/qtsd/cycle", r["t_s"], r)
    plain, detailed = read_run(tmp_path / "False.mcap"), read_run(tmp_path / "True.mcap")
    assert all("planned_flows_m3s" not in c and "currents_a" not in c for c in plain.cycles)
    for back, made in zip(detailed.cycles, records):
        assert back["planned_flows_m3s"] == made["planned_flows_m3s"] and len(made["planned_flows_m3s"]) >= 2
        assert back["currents_a"] == pytest.approx(made["currents_a"], abs=0.5e-9)  # to 1 nA
    assert [t for t, _ in detailed.messages] == ["/qtsd/cycle"] * 5  # one message per cycle, as the tools read them

    def raw(path, topic):
        with open(path, "rb") as f:
            return [m.data for _, _, m in make_reader(f).iter_messages(topics=[topic])]
    assert raw(tmp_path / "False.mcap", "/qtsd/cycle") == raw(tmp_path / "True.mcap", "/qtsd/cycle")
    assert raw(tmp_path / "False.mcap", "/qtsd/cycle/detail") == [] and len(raw(tmp_path / "True.mcap", "/qtsd/cycle/detail")) == 5


@pytest.mark.slow
@pytest.mark.parametrize("name", ["paper-table2", "leak-and-valve"])
def test_a_log_that_keeps_levels_to_0_1_nm_and_flows_to_1e_12_replays_every_command_far_inside_the_bound(
        tmp_path, name):
    """docs/log.md ("Digits and details"): the fields a replay reads keep 1e-10 m and 1e-12 m^3/s, so a
    replay reproduces every command within qtsd replay's 1e-9 m^3/s; a hundredth of it is the margin held."""
    from qtsd.tools.replay import replay

    log = tmp_path / f"{name}.mcap"
    run_scenario(load_scenario(Path(__file__).resolve().parents[2] / "config" / "scenarios" / f"{name}.toml"),
                 Config(), "mpc", log)
    report = replay(read_run(log))
    assert report.reproduced and report.compared == report.cycles > 100
    assert max(report.max_abs_diff_m3s) < 1e-11, report.max_abs_diff_m3s
