"""Identification (Section II.B): rehearsed experiments, the fits, the snippet and bad logs.

The simulated truth differs from the configured defaults in every number
identified (a1..a4 by 8-11 %, gamma by 0.08-0.13, the pumps by 8-10 % and
0.05-0.12 V), so a fit that returned the configuration could not pass.
Expected values are that truth; tolerances are the Done-when of issue 5.
"""

import json

import jsonschema
import pytest
from mcap.reader import make_reader

from qtsd.cli.main import main
from qtsd.config import Config, parse_config
from qtsd.errors import QtsdError
from qtsd.identify import identify, plan, rehearse, toml_snippet
from qtsd.identify.rehearse import run_plan
from qtsd.recording.reader import read_run
from qtsd.recording.writer import CYCLE_SCHEMA
from qtsd.scenario import parse_scenario

TRUTH_AREAS_M2 = [9.3e-6, 5.5e-6, 7.6e-6, 7.4e-6]
TRUTH_GAMMA_A, TRUTH_GAMMA_B = 0.33, 0.38
TRUTH_K_M3S_PER_V = [4.4e-6, 3.7e-6]
TRUTH_V0_V = [0.62, 0.55]  # above the configured 0.5 V, so "stopped" (0.5 V) really gives no flow
ALL = ["drain-a2", "drain-a4", "wall-a1", "wall-a3", "pump-a", "pump-b", "steady-states"]


def truth(seed=0, noise_m=0.0005, **plant):
    base = {"gamma_a": TRUTH_GAMMA_A, "gamma_b": TRUTH_GAMMA_B, "outlet_areas_m2": TRUTH_AREAS_M2,
            "sensor_noise_std_m": noise_m, "pump_flow_per_volt_m3s": TRUTH_K_M3S_PER_V,
            "pump_zero_flow_voltage_v": TRUTH_V0_V}
    base.update(plant)
    return parse_scenario({"seed": seed, "plant": base})


@pytest.fixture(scope="module")
def experiment_logs(tmp_path_factory):
    d = tmp_path_factory.mktemp("experiments")
    paths = []
    for n, kind in enumerate(ALL):  # a different noise stream for each experiment
        path = d / f"{kind}.mcap"
        rehearse(kind, path, truth(seed=10 + n), Config())
        paths.append(path)
    return paths


@pytest.mark.slow
def test_identification_recovers_the_simulated_truth_within_the_done_when(experiment_logs):
    ident = identify(experiment_logs)
    r = ident.results
    assert ident.notes == []  # the rig matches the fits' physics: no unmodelled flow to report
    for i, a in enumerate(TRUTH_AREAS_M2):
        est = r[f"a{i + 1}"].estimate
        assert est.value == pytest.approx(a, rel=0.02), f"a{i + 1}"
        lo, hi = est.interval
        assert lo < est.value < hi and (hi - lo) / a < 0.04  # an interval, and a useful one
    assert abs(r["gamma_a"].estimate.value - TRUTH_GAMMA_A) < 0.02
    assert abs(r["gamma_b"].estimate.value - TRUTH_GAMMA_B) < 0.02
    for j, p in enumerate("AB"):
        assert r[f"flow_per_volt_{p}"].estimate.value == pytest.approx(TRUTH_K_M3S_PER_V[j], rel=0.03)
        assert abs(r[f"zero_flow_voltage_{p}"].estimate.value - TRUTH_V0_V[j]) < 0.1
    # The residual of a good fit is the sensor noise (0.5 mm per reading), not a model error.
    for name in ("a1", "a2", "a3", "a4"):
        assert 0.2e-3 < r[name].residual_rms < 1.0e-3, name


@pytest.mark.slow
def test_without_noise_every_fit_is_exact(tmp_path):
    """With perfect sensors the physics of each fit is the simulator's: any error is a wrong formula."""
    paths = []
    for kind in ALL:
        rehearse(kind, tmp_path / f"{kind}.mcap", truth(noise_m=0.0), Config())
        paths.append(tmp_path / f"{kind}.mcap")
    ident = identify(paths)
    r = ident.results
    assert ident.notes == []  # and no flow the physics leaves out, with nothing to hide it
    for i, a in enumerate(TRUTH_AREAS_M2):
        assert r[f"a{i + 1}"].estimate.value == pytest.approx(a, rel=2e-3)
    assert r["gamma_a"].estimate.value == pytest.approx(TRUTH_GAMMA_A, abs=2e-3)
    assert r["gamma_b"].estimate.value == pytest.approx(TRUTH_GAMMA_B, abs=2e-3)
    for j, p in enumerate("AB"):
        assert r[f"flow_per_volt_{p}"].estimate.value == pytest.approx(TRUTH_K_M3S_PER_V[j], rel=2e-3)
        assert r[f"zero_flow_voltage_{p}"].estimate.value == pytest.approx(TRUTH_V0_V[j], abs=0.01)


@pytest.mark.slow
def test_the_snippet_is_a_configuration_with_the_identified_numbers(experiment_logs):
    ident = identify(experiment_logs)
    import tomllib

    config = parse_config(tomllib.loads(toml_snippet(ident)), "snippet")
    r = ident.results
    assert config.model.outlet_areas_m2 == pytest.approx([r[f"a{i}"].estimate.value for i in range(1, 5)], rel=1e-4)
    assert config.model.gamma_a == pytest.approx(r["gamma_a"].estimate.value, abs=1e-4)
    assert config.pumps.flow_per_volt_m3s == pytest.approx(TRUTH_K_M3S_PER_V, rel=0.03)
    assert "95% CI" in toml_snippet(ident) and "residual RMS" in toml_snippet(ident)


def test_a_number_no_log_identifies_is_kept_from_the_recorded_configuration(tmp_path):
    path = tmp_path / "drain.mcap"
    rehearse("drain-a2", path, truth(), Config())
    import tomllib

    text = toml_snippet(identify([path]))
    config = parse_config(tomllib.loads(text), "snippet")
    defaults = Config().model.outlet_areas_m2
    assert config.model.outlet_areas_m2[1] == pytest.approx(TRUTH_AREAS_M2[1], rel=0.02)
    assert [config.model.outlet_areas_m2[i] for i in (0, 2, 3)] == [defaults[i] for i in (0, 2, 3)]
    assert "a1 = 8.5e-06 m^2, not identified, kept from the configuration" in text
    assert "gamma_a" not in text and "[pumps]" not in text


@pytest.mark.slow
def test_a_rehearsal_log_is_a_manual_mode_log_in_the_standard_contract(tmp_path):
    path = tmp_path / "wall.mcap"
    rehearse("wall-a1", path, truth(), Config())
    with path.open("rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        validators = {c.topic: jsonschema.Draft202012Validator(json.loads(summary.schemas[c.schema_id].data))
                      for c in summary.channels.values()}
        assert json.loads(summary.schemas[1].data) == CYCLE_SCHEMA  # with "manual" in the mode enum
        cycles = 0
        for _, channel, message in reader.iter_messages():
            msg = json.loads(message.data)
            validators[channel.topic].validate(msg)
            if channel.topic == "/qtsd/cycle":
                # the daemon's manual mode: the controller's estimate runs alongside (a bumpless return to auto)
                assert msg["mode"] == "manual" and "estimate_m" in msg
                cycles += 1
        meta = {m.name: m.metadata for m in reader.iter_metadata()}["qtsd"]
    assert json.loads(meta["experiment"])["kind"] == "wall-a1"
    assert json.loads(meta["config"])["controller"]["period_s"] == 1.0  # the wall test samples at 1 s
    assert cycles == 1081  # 1080 s at 1 s, both ends


def _identify_error(paths, experiment=None) -> str:
    with pytest.raises(QtsdError) as e:
        identify(paths, experiment)
    return str(e.value)


def test_an_auto_mode_log_is_not_an_experiment(tmp_path):
    from qtsd.sim.dry_run import run_scenario

    path = tmp_path / "auto.mcap"
    run_scenario(parse_scenario({"duration_s": 200.0}), Config(), log_path=path)
    message = _identify_error([path], "drain-a2")
    assert "no cycle in manual mode" in message


def test_the_experiment_given_must_match_the_one_recorded(tmp_path):
    path = tmp_path / "drain.mcap"
    rehearse("drain-a2", path, truth(), Config())
    assert "holds the experiment 'drain-a2', not 'wall-a1'" in _identify_error([path], "wall-a1")


def test_a_drain_test_with_the_wall_in_place_is_refused(tmp_path):
    p = plan("drain-a2", truth(), Config())
    wall_in = p.scenario.model_copy(update={"plant": p.scenario.plant.model_copy(
        update={"wall_removed_t1_t2": False, "initial_levels_m": [0.18, 0.18, 0.05, 0.03]})})
    run_plan(p.__class__(p.experiment, wall_in, p.phases, p.period_s), tmp_path / "x.mcap", Config())
    assert "with the common wall removed they are one tank" in _identify_error([tmp_path / "x.mcap"])


def test_a_drain_test_too_short_is_refused(tmp_path):
    p = plan("drain-a2", truth(), Config())
    run_plan(p.__class__(p.experiment, p.scenario.model_copy(update={"duration_s": 20.0}), p.phases, p.period_s),
             tmp_path / "x.mcap", Config())
    message = _identify_error([tmp_path / "x.mcap"])
    assert "only 6 readings" in message and "needs 10 or more" in message


def test_a_drain_test_with_every_sensor_failed_is_refused(tmp_path):
    events = [{"kind": "sensor_open", "at_s": 0.0, "channel": c, "duration_s": 1000.0} for c in (1, 2, 3, 4)]
    scenario = truth().model_copy(update={"event": parse_scenario({"event": events}).event})
    rehearse("drain-a2", tmp_path / "x.mcap", scenario, Config())
    # as on the daemon: with no level measured the safety layer holds the safe state, manual or not
    message = _identify_error([tmp_path / "x.mcap"])
    assert "no cycle in manual mode (the log's modes: safe)" in message


def test_a_pump_calibration_with_an_outlet_open_is_refused(tmp_path):
    p = plan("pump-a", truth(), Config())
    open_outlets = p.scenario.model_copy(update={"plant": p.scenario.plant.model_copy(
        update={"outlet_areas_m2": TRUTH_AREAS_M2})})
    run_plan(p.__class__(p.experiment, open_outlets, p.phases, p.period_s), tmp_path / "x.mcap", Config())
    assert "shut the outlets of T2 and T4" in _identify_error([tmp_path / "x.mcap"])


def test_steady_states_that_have_not_settled_are_refused(tmp_path):
    p = plan("steady-states", truth(), Config())
    short = [p.phases[0].__class__(k * 450.0, ph.flows_m3s) for k, ph in enumerate(p.phases)]
    run_plan(p.__class__(p.experiment, p.scenario.model_copy(update={"duration_s": 1800.0}), short, p.period_s),
             tmp_path / "x.mcap", Config())
    assert "hold each flow pair until the levels settle" in _identify_error([tmp_path / "x.mcap"])


def test_the_cli_prints_one_line_and_exits_2_on_a_bad_log(tmp_path, capsys):
    bad = tmp_path / "not-a-log.mcap"
    bad.write_bytes(b"hello")
    assert main(["identify", str(bad)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("qtsd identify:") and "not-a-log.mcap" in err and "\n" not in err


def test_the_cli_rehearses_and_writes_a_snippet(tmp_path, capsys):
    log, out = tmp_path / "d.mcap", tmp_path / "fit.toml"
    assert main(["rehearse", "drain-a4", "--log", str(log)]) == 0
    assert main(["identify", str(log), "--out", str(out)]) == 0
    import tomllib

    # Without --scenario the truth is the Table II plant: a4 = 6.7e-6 m^2.
    a4 = tomllib.loads(out.read_text())["model"]["outlet_areas_m2"][3]
    assert a4 == pytest.approx(6.7e-6, rel=0.02)
    assert "a4 = " in capsys.readouterr().out


def daemon_log(dst, parts, form="data"):
    """A log as the daemon writes it: no `experiment` metadata, the cycles of each
    (rehearsal log, experiment name) one after the other, each part marked by the
    daemon's experiment_start / experiment_end events (name None: not marked).
    form "data": the payload in the event's data (qtsd.runtime.events); "json": as the daemon
    wrote it before, JSON in the detail."""
    from qtsd.runtime import events
    from qtsd.recording.reader import read_run
    from qtsd.recording.writer import Recorder

    first = read_run(parts[0][0])
    offset = 0.0
    with Recorder(dst, 1_700_000_000_000_000_000, {k: v for k, v in first.metadata.items() if k != "experiment"}) as rec:
        for src, name in parts:
            cycles = read_run(src).cycles
            if name:
                if form == "data":
                    rec.event(offset, "experiment_start", *events.experiment_start(name, []))
                else:
                    rec.event(offset, "experiment_start", json.dumps({"name": name, "steps": []}))
            for c in cycles:
                c = dict(c, t_s=c["t_s"] + offset)
                rec.write("/qtsd/cycle", c["t_s"], c)
            end = cycles[-1]["t_s"] + offset
            if name:
                if form == "data":
                    rec.event(end, "experiment_end", *events.experiment_end(name, "complete"))
                else:
                    rec.event(end, "experiment_end", json.dumps({"name": name, "why": "complete"}))
            offset = end + 100.0


def test_a_log_that_does_not_record_its_experiment_takes_it_from_the_command_line(tmp_path):
    """Logs of the daemon's manual mode carry no experiment: --experiment names it, once per log."""
    rehearse("drain-a2", tmp_path / "a0.mcap", truth(seed=1), Config())
    rehearse("drain-a4", tmp_path / "b0.mcap", truth(seed=2), Config())
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    daemon_log(a, [(tmp_path / "a0.mcap", None)])
    daemon_log(b, [(tmp_path / "b0.mcap", None)])
    assert "give --experiment" in _identify_error([a])
    r = identify([a, b], ["drain-a2", "drain-a4"]).results
    assert r["a2"].estimate.value == pytest.approx(TRUTH_AREAS_M2[1], rel=0.02)
    assert r["a4"].estimate.value == pytest.approx(TRUTH_AREAS_M2[3], rel=0.02)
    # The drain-a4 log called a drain-a2: T1 and T2 kept their wall, and that shows.
    assert "with the common wall removed they are one tank" in _identify_error([a, b], ["drain-a2", "drain-a2"])
    assert "2 --experiment for 1 logs" in _identify_error([a], ["drain-a2", "drain-a4"])


@pytest.mark.slow
@pytest.mark.parametrize("form", ["data", "json"])
def test_one_daemon_log_holds_several_experiments_named_by_qtsd_ctl_experiment(tmp_path, form):
    """`qtsd ctl experiment drain-a2 ...` then `... drain-a4 ...` in one run: each is fitted on its own part,
    whether the events carry the name in their data or (logs before qtsd.runtime.events) as JSON in the detail."""
    rehearse("drain-a2", tmp_path / "a0.mcap", truth(seed=1), Config())
    rehearse("drain-a4", tmp_path / "b0.mcap", truth(seed=2), Config())
    rehearse("wall-a1", tmp_path / "c0.mcap", truth(seed=3), Config())
    day = tmp_path / "day.mcap"
    # Between the two drains, an unmarked stretch (the operator refilling, say) that no fit may use.
    daemon_log(day, [(tmp_path / "a0.mcap", "drain-a2"), (tmp_path / "c0.mcap", None),
                     (tmp_path / "b0.mcap", "drain-a4")], form)
    ident = identify([day])
    assert sorted(ident.results) == ["a2", "a4"]
    assert ident.results["a2"].estimate.value == pytest.approx(TRUTH_AREAS_M2[1], rel=0.02)
    assert ident.results["a4"].estimate.value == pytest.approx(TRUTH_AREAS_M2[3], rel=0.02)
    assert [kind for _, kind in ident.logs] == ["drain-a2", "drain-a4"]
    other = tmp_path / "other.mcap"
    daemon_log(other, [(tmp_path / "a0.mcap", "drain-T2-T4")], form)
    message = _identify_error([other])
    assert "(it holds drain-T2-T4)" in message and "qtsd ctl experiment drain-a2" in message


def test_a_rehearsal_of_an_experiment_that_overfills_a_tank_trips_as_the_daemon_in_manual_mode(tmp_path):
    # The mistake: pump A's last flow held to the end of a 600 s run (the pump calibration's set-up:
    # outlets of T2 and T4 shut). The daemon's safety layer stops pump A when T1 reaches its trip level
    # (docs/safety.md: a trip stops every pump feeding the tank, latched); before, a rehearsal
    # ran the pumps without the safety layer and the tanks overflowed in the dry run.
    p = plan("pump-a", truth(), Config())
    mistake = p.__class__(p.experiment, p.scenario.model_copy(update={"duration_s": 600.0}), p.phases[:-1],
                          p.period_s)
    run_plan(mistake, tmp_path / "x.mcap", Config())
    run = read_run(tmp_path / "x.mcap")
    trip_m = Config().safety.trip_level_m[0]
    (trip,) = [e for e in run.events if e["kind"] == "trip"]
    assert trip["detail"].startswith("T1 at ") and f">= trip level {trip_m} m" in trip["detail"]
    assert "pump(s) A stopped until an operator resets the trip" in trip["detail"]
    after = [c for c in run.cycles if c["t_s"] > trip["t_s"]]
    assert after and all(c["pump_flow_m3s"][0] == 0.0 and c["mode"] == "manual" for c in after)
    assert all("high_high:T1" in c["trips"] for c in after)
    # the true T1 stops rising within a cycle of the trip: one period of pump A's flow at most above it
    true_max = max(s["levels_m"][0] for s in run.plant)
    assert trip_m <= true_max < trip_m + 0.005
