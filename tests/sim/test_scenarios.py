"""The Done-when of the core issue: the paper's Table II result, and scenarios that must not crash."""

from __future__ import annotations

import json
from pathlib import Path

import jsonschema
import pytest
from mcap.reader import make_reader

from qtsd.cli.main import main
from qtsd.config import Config
from qtsd.recording.reader import to_record
from qtsd.scenario import DEFAULT_SCENARIO, load_scenario
from qtsd.sim.dry_run import run_scenario

ROOT = Path(__file__).resolve().parents[2]
SCENARIOS = ROOT / "config" / "scenarios"
LIMITS = Config().limits


@pytest.fixture(scope="module")
def table2_runs(tmp_path_factory):
    log = tmp_path_factory.mktemp("logs") / "mpc.mcap"
    scenario = load_scenario(SCENARIOS / "paper-table2.toml")
    return {
        "mpc": run_scenario(scenario, Config(), "mpc", log),
        "lqr": run_scenario(scenario, Config(), "lqr"),
        "log": log,
    }


def test_shipped_table2_file_is_the_builtin_default():
    assert load_scenario(SCENARIOS / "paper-table2.toml") == DEFAULT_SCENARIO
    assert DEFAULT_SCENARIO.plant.gamma_a == 0.40 and DEFAULT_SCENARIO.plant.gamma_b == 0.35


@pytest.mark.slow
def test_mpc_is_offset_free_on_table2(table2_runs):
    run = table2_runs["mpc"]
    assert len(run.segments) == 2  # the setpoint moves at 500 s
    for seg in run.segments:
        assert abs(seg.offset_h2_m) < 0.5e-3, seg
        assert abs(seg.offset_h4_m) < 0.5e-3, seg
    assert run.failed_solves == 0


def test_lqr_keeps_an_offset_on_table2(table2_runs):
    worst = max(max(abs(s.offset_h2_m), abs(s.offset_h4_m)) for s in table2_runs["lqr"].segments)
    assert worst > 2e-3


@pytest.mark.parametrize("kind", ["mpc", "lqr"])
def test_neither_controller_breaks_the_flow_limits(table2_runs, kind):
    flows = table2_runs[kind].flows_m3s
    assert flows.min() >= LIMITS.flow_min_m3s - 1e-15
    assert flows.max() <= LIMITS.flow_max_m3s + 1e-15
    assert table2_runs[kind].worst_flow_violation_m3s == 0.0


def test_mpc_keeps_every_true_level_within_limits(table2_runs):
    levels = table2_runs["mpc"].true_levels_m[1:]  # the first sample is the given initial state
    assert levels.min() >= LIMITS.level_min_m
    assert levels.max() <= LIMITS.level_max_m


def _messages(path):
    with open(path, "rb") as f:
        reader = make_reader(f)
        schemas = {}
        out = []
        for schema, channel, message in reader.iter_messages():
            schemas[channel.topic] = json.loads(schema.data)
            out.append((channel.topic, json.loads(message.data), message.log_time))
        metadata = {m.name: m.metadata for m in reader.iter_metadata()}
    return schemas, out, metadata


@pytest.mark.slow
def test_log_contract(table2_runs):
    schemas, messages, metadata = _messages(table2_runs["log"])
    cycles = [m for t, m, _ in messages if t == "/qtsd/cycle"]
    plant = [m for t, m, _ in messages if t == "/qtsd/sim/plant"]
    assert len(cycles) == len(plant) == table2_runs["mpc"].cycles == 375
    validators = {topic: jsonschema.Draft202012Validator(schema) for topic, schema in schemas.items()}
    for schema in schemas.values():
        jsonschema.Draft202012Validator.check_schema(schema)
    for topic, message, _ in messages:
        validators[topic].validate(message)  # one validator per channel: validate() would rebuild it per message
    cycles = [to_record("/qtsd/cycle", c) for c in cycles]  # as the qtsd tools read them: lists
    for c in cycles:
        assert len(c["levels_m"]) == 4 and len(c["setpoint_m"]) == 2 and len(c["pump_flow_m3s"]) == 2
        assert c["mode"] == "auto" and c["qp_status"] in ("PIQP_SOLVED", "ACTIVE_SET", "UNCONSTRAINED")
    # The run starts 30-40 mm below the setpoint: the pumps run at their upper limit, a bound is
    # active and the QP's constrained path must solve (PIQP, or an active set certified optimal, mpc.py);
    # a cycle whose flow sits on a pump limit never takes the unconstrained shortcut.
    limits = (LIMITS.flow_min_m3s, LIMITS.flow_max_m3s)
    on_limit = [c for c in cycles if any(abs(q - lim) < 1e-12 for q in c["controller_flows_m3s"] for lim in limits)]
    assert cycles[0]["controller_flows_m3s"] == pytest.approx([limits[1]] * 2, abs=1e-12)
    assert on_limit and all(c["qp_status"] in ("PIQP_SOLVED", "ACTIVE_SET") for c in on_limit)
    # Settled at the setpoint (the last 100 s), no limit is near: every one of those is unconstrained.
    assert all(c["qp_status"] == "UNCONSTRAINED" for c in cycles if c["t_s"] >= 1400.0)
    times = [lt for t, _, lt in messages if t == "/qtsd/cycle"]
    assert all(b - a == 4_000_000_000 for a, b in zip(times, times[1:]))  # 4 s apart, in ns
    assert json.loads(metadata["qtsd"]["scenario"])["plant"]["gamma_a"] == 0.40
    assert json.loads(metadata["qtsd"]["config"])["controller"]["period_s"] == 4.0


@pytest.mark.slow
@pytest.mark.parametrize("name", ["leak-and-valve", "unreachable-setpoint", "sensor-faults"])
def test_other_scenarios_run_to_the_end_and_log_what_happened(tmp_path, name):
    scenario = load_scenario(SCENARIOS / f"{name}.toml")
    log = tmp_path / "run.mcap"
    run = run_scenario(scenario, Config(), "mpc", log)
    assert run.cycles == int(scenario.duration_s / 4.0)
    schemas, messages, _ = _messages(log)
    events = [m for t, m, _ in messages if t == "/qtsd/event"]
    logged_kinds = {e["kind"] for e in events}
    assert {e.kind for e in scenario.event} <= logged_kinds
    assert {"start", "stop"} <= logged_kinds
    flows = run.flows_m3s
    running = flows[flows != 0.0]  # 0 is the safe state during a DAQ failure
    assert running.min() >= LIMITS.flow_min_m3s - 1e-15 and running.max() <= LIMITS.flow_max_m3s + 1e-15
    if name == "unreachable-setpoint":
        assert run.clipped_targets > 0
        assert abs(run.segments[-1].offset_h2_m) < 0.5e-3 and abs(run.segments[-1].offset_h4_m) < 0.5e-3
    if name == "leak-and-valve":
        assert abs(run.segments[-1].offset_h2_m) < 0.5e-3 and abs(run.segments[-1].offset_h4_m) < 0.5e-3
    if name == "sensor-faults":
        cycles = [m for t, m, _ in messages if t == "/qtsd/cycle"]
        daq = [c for c in cycles if 800 <= c["t_s"] < 820]
        assert daq and all(c["mode"] == "safe" and c["pump_flow_m3s"] == {"pump_a": 0.0, "pump_b": 0.0}
                           for c in daq)
        opened = [c for c in cycles if 200 <= c["t_s"] < 240]  # the open h2 loop: its level is left out
        assert opened and all(c["sensor_status"][1] == "failed" and "h2" not in c["levels_m"] for c in opened)


@pytest.mark.slow
def test_other_mismatches_stay_offset_free():
    base = DEFAULT_SCENARIO.model_dump()
    for ga, gb in [(0.15, 0.15), (0.30, 0.40), (0.35, 0.20)]:
        base["plant"].update(gamma_a=ga, gamma_b=gb)
        run = run_scenario(type(DEFAULT_SCENARIO).model_validate(base), Config(), "mpc")
        for seg in run.segments:
            assert abs(seg.offset_h2_m) < 0.5e-3 and abs(seg.offset_h4_m) < 0.5e-3, (ga, gb, seg)


def test_sim_command_prints_summary_and_writes_log(tmp_path, capsys):
    log = tmp_path / "out.mcap"
    assert main(["sim", str(SCENARIOS / "paper-table2.toml"), "--log", str(log)]) == 0
    out = capsys.readouterr().out
    assert "offset h2/h4" in out and "ripple h2/h4" in out and "failed solves 0" in out
    assert log.stat().st_size > 0


@pytest.mark.parametrize("body, needle", [
    ("duration_s = 100\n[[setpoint]]\nat_s = 0\nh2_m = 0.09\nh4_m = 0.07\n[[event]]\nkind = 'flood'\nat_s = 1\n",
     "`event.1.kind` = 'flood'"),  # numbered from 1, as campaign keys are (the first [[event]])
    ("duration_s = -5\n", "duration_s"),
    ("duration_s = 100\n[plant]\ngamma_c = 0.3\n", "gamma_c"),
    ("duration_s = 100\n[[setpoint]]\nat_s = 50\nh2_m = 0.09\nh4_m = 0.07\n", "at_s = 0"),
])
def test_bad_scenario_gives_one_clear_error(tmp_path, capsys, body, needle):
    path = tmp_path / "bad.toml"
    path.write_text(body)
    assert main(["sim", str(path)]) == 2
    err = capsys.readouterr().err
    assert needle in err and "Traceback" not in err and str(path) in err


@pytest.mark.slow
def test_compare_writes_table_and_figure(tmp_path):
    assert main(["compare", str(SCENARIOS / "paper-table2.toml"), "--out", str(tmp_path)]) == 0
    table = (tmp_path / "comparison.md").read_text()
    assert "| mpc |" in table and "| lqr |" in table
    assert (tmp_path / "comparison.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


# --- issue 10: scenarios that were a traceback or ran as nonsense -----------------------
# Each was a traceback (exit 1) or a run before the strict scenario; now one line and exit 2.

SP = "[[setpoint]]\nat_s = {}\nh2_m = 0.09\nh4_m = 0.07\n"


@pytest.mark.parametrize("body, needle", [
    ("seed = -5\n", "seed"),  # numpy: "expected non-negative integer"
    ("duration_s = 3\n", "duration_s"),  # shorter than the 4 s period: 0 cycles, a reduction of nothing
    ("duration_s = 1e-9\n", "duration_s"),
    ("duration_s = 1e300\n", "duration_s"),  # "Maximum allowed dimension exceeded"
    ("duration_s = 1e12\n", "duration_s"),  # tried to allocate 1.82 TiB
    ("[plant]\ninitial_levels_m = [5, 5, 5, 5]\n", "initial_levels_m"),  # 5 m in a 0.2 m tank
    ("[plant]\ninitial_levels_m = [0.25, 0.05, 0.05, 0.05]\n", "tank top"),  # above model.tank_height_m
    ("duration_s = 200\n" + SP.format(0) + SP.format(100) + SP.format(100), "at_s = 100"),  # two at one time
    ('seed = "1"\n', "seed"),  # no coercion of strings to numbers
    ("duration_s = true\n", "duration_s"),
    ("[plant]\nsensor_noise_std_m = 1e300\n", "sensor_noise_std_m"),
    ("duration_s = 100\n[[event]]\nkind = 'leak'\nat_s = 1\ntank = 2\narea_m2 = 0.05\n", "not smaller than the tank"),
], ids=["seed-negative", "duration-3", "duration-1e-9", "duration-1e300", "duration-1e12", "initial-5m",
        "initial-above-top", "setpoints-same-time", "seed-string", "duration-bool", "noise-1e300",
        "leak-wider-than-tank"])
def test_bad_scenario_values_are_one_line(tmp_path, capsys, body, needle):
    path = tmp_path / "bad.toml"
    path.write_text(body)
    assert main(["sim", str(path)]) == 2
    out, err = capsys.readouterr()
    assert needle in err and str(path) in err, err
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
    assert "cycles" not in out  # nothing ran


def test_a_scenario_fifo_is_refused_for_every_command(tmp_path, capsys):
    import os

    fifo = tmp_path / "scenario.toml"
    os.mkfifo(fifo)
    for argv in (["sim", str(fifo)], ["rehearse", "drain-a2", "--log", str(tmp_path / "x.mcap"),
                                      "--scenario", str(fifo)]):
        assert main(argv) == 2, argv
        assert "not a regular file" in capsys.readouterr().err


def test_a_short_scenario_that_holds_one_period_runs(tmp_path, capsys):
    path = tmp_path / "short.toml"
    path.write_text("duration_s = 4\n")
    assert main(["sim", str(path)]) == 0
    assert "1 cycles" in capsys.readouterr().out


# One value just outside each bound of the scenario table (docs/scenarios.md) (and, where given, one inside).
SCENARIO_BOUNDS = [
    ({"plant": {"gamma_a": 1.01}}, {"plant": {"gamma_a": 1.0}}, "plant.gamma_a"),
    ({"plant": {"outlet_areas_m2": [0.11, 6e-6, 8.5e-6, 6.7e-6]}}, None, "plant.outlet_areas_m2"),
    ({"plant": {"sensor_noise_std_m": 1.01}}, {"plant": {"sensor_noise_std_m": 1.0}}, "sensor_noise_std_m"),
    ({"plant": {"pump_zero_flow_voltage_v": [0.5, 10.5]}}, {"plant": {"pump_zero_flow_voltage_v": [0.5, 10]}},
     "pump_zero_flow_voltage_v"),
    ({"plant": {"pump_flow_per_volt_m3s": [4e-6, 1.1e-3]}}, None, "pump_flow_per_volt_m3s"),
    ({"setpoint": [{"at_s": 0, "h2_m": 0.25, "h4_m": 0.07}]}, {"setpoint": [{"at_s": 0, "h2_m": 0.2, "h4_m": 0.07}]},
     "tank top"),
    ({"event": [{"kind": "sensor_bias", "at_s": 1, "channel": 1, "bias_m": -1.01}]},
     {"event": [{"kind": "sensor_bias", "at_s": 1, "channel": 1, "bias_m": -1.0}]}, "bias_m"),
    ({"event": [{"kind": "daq_error", "at_s": 1, "duration_s": 1.1e7}]}, None,
     "event.daq_error.1.duration_s"),  # the campaign key of the first daq_error event
    ({"event": [{"kind": "daq_error", "at_s": 1.1e7, "duration_s": 1}]}, None, "at_s"),
    ({"seed": 2**63}, {"seed": 2**63 - 1}, "seed"),
    ({"duration_s": 0.09}, {"duration_s": 0.1}, "duration_s"),
    ({"setpoint": [{"at_s": float(k), "h2_m": 0.09, "h4_m": 0.07} for k in range(10_001)], "duration_s": 2e4},
     None, "setpoint"),
]


@pytest.mark.parametrize("outside, inside, named", SCENARIO_BOUNDS, ids=[n for _, _, n in SCENARIO_BOUNDS])
def test_each_documented_scenario_bound_is_enforced(outside, inside, named):
    from qtsd.errors import ConfigError
    from qtsd.scenario import parse_scenario

    with pytest.raises(ConfigError, match=named):
        parse_scenario(outside).check_fits(Config())
    if inside is not None:
        parse_scenario(inside).check_fits(Config())


def test_the_daemon_refuses_a_scenario_that_does_not_fit_the_tanks(tmp_path, capsys):
    path = tmp_path / "deep.toml"
    path.write_text("[plant]\ninitial_levels_m = [5, 5, 5, 5]\n")
    status = main(["run", "--scenario", str(path), "--cycles", "1", "--speed", "100",
                   "--socket", str(tmp_path / "s.sock")])
    err = capsys.readouterr().err
    assert status == 2 and str(path) in err and "tank top" in err and len(err.strip().splitlines()) == 1


def test_a_dry_run_too_long_to_hold_is_refused_before_it_starts(tmp_path, capsys):
    # 1e7 s (the longest scenario) at a 1 s period is 10 million cycles: more than the 2.5 million a
    # dry run keeps in memory (docs/scenarios.md, "Scenario reference"); before, 1e12 s tried to allocate 1.8 TiB.
    path, config = tmp_path / "long.toml", tmp_path / "fast.toml"
    path.write_text("duration_s = 1e7\n")
    config.write_text("[controller]\nperiod_s = 1\n")
    assert main(["sim", str(path), "--config", str(config), "--log", str(tmp_path / "x.mcap")]) == 2
    err = capsys.readouterr().err
    assert "10000000 cycles" in err and "2500000" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "x.mcap").exists()  # refused before anything was written


@pytest.mark.slow
def test_the_summary_offset_is_signed_and_the_noise_is_in_the_ripple_not_in_it():
    """The paper's offset is the signed mean of the true level's error; the noise must not show up in it."""
    base = DEFAULT_SCENARIO.model_dump()
    base["plant"].update(sensor_noise_std_m=0.0)
    quiet = run_scenario(type(DEFAULT_SCENARIO).model_validate(base), Config(), "mpc")
    base["plant"].update(sensor_noise_std_m=2e-3)  # four times the paper's noise
    noisy = run_scenario(type(DEFAULT_SCENARIO).model_validate(base), Config(), "mpc")
    for q, n in zip(quiet.segments, noisy.segments):
        # noise-free: offset and ripple both within 0.1 mm (the first segment still settles at 400-500 s)
        assert abs(q.offset_h2_m) < 1e-4 and abs(q.offset_h4_m) < 1e-4 and q.ripple_h2_m < 1e-4, q
        # noisy: the true level wanders (ripple), while its mean stays closer to the setpoint than the ripple
        assert n.ripple_h2_m > 0.2e-3 and n.ripple_h4_m > 0.2e-3, n
        assert n.measured_offset_h2_m != n.offset_h2_m  # the measured mean carries the noise the truth does not
        assert abs(n.offset_h2_m) < n.ripple_h2_m and abs(n.offset_h4_m) < n.ripple_h4_m, n
    # the LQR of the paper keeps an offset whose sign the summary shows: h2 below its setpoint, h4 above
    lqr = run_scenario(DEFAULT_SCENARIO, Config(), "lqr").segments[-1]
    assert lqr.offset_h2_m < -1e-3 and lqr.offset_h4_m > 3e-3, lqr
