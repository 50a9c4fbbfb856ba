"""model.adaptation = "adopt" in the closed loop, against the issue's done-when (issue 22).

Plants: the paper's Table II experiment (config/scenarios/paper-table2.toml: plant gammas 0.40/0.35
against the model's 0.25/0.25, 0.5 mm noise, setpoint step at 500 s), the same with a perfect model,
and the gain-flipped plant of config/scenarios/wrong-gain-sign.toml (gamma 0.6/0.6). IAE is of the
plant's true h2 and h4 (the simulator's /qtsd/sim/plant) against the setpoint, per segment.
"""

from __future__ import annotations

import copy
import tomllib

import numpy as np
import pytest

from qtsd.config import parse_config
from qtsd.recording.reader import read_run
from qtsd.scenario import load_scenario, parse_scenario
from qtsd.sim.dry_run import run_scenario

SEGMENTS = ((0.0, 500.0), (500.0, 1500.0))
TABLE_II = {"gamma_a": 0.40, "gamma_b": 0.35}
SEEDS = (0, 1, 2)

with open("config/scenarios/paper-table2.toml", "rb") as f:
    _BASE = tomllib.load(f)


def _scenario(seed: int, plant: dict):
    data = copy.deepcopy(_BASE)
    data["seed"] = seed
    data["plant"].update(plant)
    return parse_scenario(data)


def _run(tmp_path, scenario, model: dict):
    path = tmp_path / f"{len(list(tmp_path.iterdir()))}.mcap"
    run_scenario(scenario, parse_config({"model": model}), log_path=path)
    return read_run(path)


def _iae_mm_s(run) -> list[float]:
    truth = {round(p["t_s"], 6): p["levels_m"] for p in run.plant}
    t = np.array([c["t_s"] for c in run.cycles])
    h = np.array([truth[round(c["t_s"], 6)] for c in run.cycles])
    error = np.abs(h[:, [1, 3]] - np.array([c["setpoint_m"] for c in run.cycles])).sum(axis=1)
    period = run.config.controller.period_s
    return [float(error[(t >= a) & (t < b)].sum() * period * 1e3) for a, b in SEGMENTS]


def _adoptions(run) -> list[dict]:
    return [e for e in run.events if e["kind"] == "adaptation" and e["detail"].startswith("adopted")]


@pytest.fixture(scope="module")
def table_ii(tmp_path_factory):
    runs = {}
    for seed in SEEDS:
        tmp = tmp_path_factory.mktemp(f"seed{seed}")
        scenario = _scenario(seed, TABLE_II)
        runs[seed] = {"off": _run(tmp, scenario, {}), "adopt": _run(tmp, scenario, {"adaptation": "adopt"}),
                      "true": _run(tmp, scenario, TABLE_II)}
    return runs


@pytest.mark.parametrize("seed", SEEDS)
def test_the_first_adoption_comes_within_600_s_and_takes_a_split_near_the_plant(table_ii, seed):
    run = table_ii[seed]["adopt"]
    adoptions = _adoptions(run)
    assert adoptions and adoptions[0]["t_s"] <= 600.0
    used = [c["model_gamma"] for c in run.cycles if c["t_s"] > adoptions[0]["t_s"]]
    assert all(g == pytest.approx([0.40, 0.35], abs=0.02) for g in used)
    # at most one adoption per adaptation period
    times = [e["t_s"] for e in adoptions]
    assert all(b - a >= run.config.model.adaptation_period_s for a, b in zip(times, times[1:]))


@pytest.mark.parametrize("seed", SEEDS)
def test_after_the_adoption_the_iae_is_within_15_percent_of_the_true_model(table_ii, seed):
    adopt, true = _iae_mm_s(table_ii[seed]["adopt"]), _iae_mm_s(table_ii[seed]["true"])
    off = _iae_mm_s(table_ii[seed]["off"])
    # the second segment is the first whole one after the first adoption (at 300-600 s)
    assert adopt[1] <= 1.15 * true[1], (adopt, true)
    assert adopt[1] < off[1]  # and the wrong model's price is paid back


@pytest.mark.parametrize("seed", SEEDS)
def test_the_switch_is_bumpless(table_ii, seed):
    run = table_ii[seed]["adopt"]
    flows = np.array([c["controller_flows_m3s"] for c in run.cycles])
    moves = np.abs(np.diff(flows, axis=0)).max(axis=1)
    t = np.array([c["t_s"] for c in run.cycles])
    at = [int(np.searchsorted(t, e["t_s"])) for e in _adoptions(run)]
    # the move into the first step on the new model is no larger than the moves the noise makes anyway
    usual = np.percentile(moves[t[1:] > 100.0], 99)
    assert all(moves[k - 1] <= usual for k in at), (moves[[k - 1 for k in at]], usual)


def test_a_replay_of_an_adapting_run_reproduces_every_command(table_ii):
    from qtsd.tools.replay import replay

    run = table_ii[0]["adopt"]
    assert _adoptions(run)
    report = replay(run)
    assert report.compared == len(run.cycles) and report.differing_cycles == 0


def test_on_a_perfect_model_adopt_costs_at_most_2_percent(tmp_path):
    for seed in SEEDS:
        scenario = _scenario(seed, {"gamma_a": 0.25, "gamma_b": 0.25})
        off = _iae_mm_s(_run(tmp_path, scenario, {}))
        adopt = _iae_mm_s(_run(tmp_path, scenario, {"adaptation": "adopt"}))
        assert all(a <= 1.02 * o for a, o in zip(adopt, off)), (seed, adopt, off)


def test_the_gain_flipped_plant_is_never_adopted_and_the_gain_alarm_acts_as_without(tmp_path):
    scenario = load_scenario("config/scenarios/wrong-gain-sign.toml")
    off, adopt = _run(tmp_path, scenario, {}), _run(tmp_path, scenario, {"adaptation": "adopt"})
    assert not _adoptions(adopt)
    assert all(c["model_gamma"] == [0.25, 0.25] for c in adopt.cycles)
    assert "refuse_sign" in {c["adaptation_advice"] for c in adopt.cycles}

    def raised(run):
        return [e["t_s"] for e in run.events if e["kind"] == "alarm" and "model_gain_mismatch" in e["detail"]]

    assert raised(adopt) and raised(adopt) == raised(off)
    assert [c["output_v"] for c in adopt.cycles] == [c["output_v"] for c in off.cycles]
