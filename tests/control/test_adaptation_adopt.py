"""model.adaptation = "adopt" in the closed loop, against the issue's done-when (issue 22).

Two mismatches, 0.5 mm of noise, seeds 0-2, each run with adaptation off, with adopt, and with the
model configured with the plant's true parameters:
- Table II's (config/scenarios/paper-table2.toml: plant gammas 0.40/0.35 against the model's 0.25/0.25,
  outlets right), its setpoint step at 500 s held to 3000 s instead of 1500 s (below);
- the second (config/scenarios/second-mismatch.toml: gammas 0.33/0.42 and outlets a2, a4 6.6 and
  6.1 mm^2 against 6.0 and 6.7; steps at 500 s and 2000 s).
Also the same with a perfect model, and the gain-flipped plant of config/scenarios/wrong-gain-sign.toml
(gamma 0.6/0.6). IAE is of the plant's true h2 and h4 (the simulator's /qtsd/sim/plant) against the
setpoint, per segment (from one setpoint to the next). The signed offset of a segment is the mean of
the true h2 - setpoint (and h4's) over the segment's second half: held 1250 s or more, so that it is
the controller's and not the noise's (over 500 s, the true model's own mean moves 0.1 mm with the
noise's seed: measured on the shipped 1500 s Table II run).
"""

from __future__ import annotations

import copy
import re
import tomllib

import numpy as np
import pytest

from qtsd.config import parse_config
from qtsd.recording.reader import read_run
from qtsd.scenario import load_scenario, parse_scenario
from qtsd.sim.dry_run import run_scenario

TABLE_II = {"gamma_a": 0.40, "gamma_b": 0.35}
SECOND = {"gamma_a": 0.33, "gamma_b": 0.42, "outlet_areas_m2": [8.5e-6, 6.6e-6, 8.5e-6, 6.1e-6]}  # its [plant]
SEEDS = (0, 1, 2)
OFFSET_MAX_M = 1e-4  # the 0.1 mm
pytestmark = pytest.mark.slow  # 18 dry runs of up to 3500 s, about a minute on the 2-core sandbox


def _load(path: str) -> dict:
    with open(path, "rb") as f:
        return tomllib.load(f)


MISMATCHES = {  # the scenario's data, and the model with the plant's true parameters
    "table_ii": ({**_load("config/scenarios/paper-table2.toml"), "duration_s": 3000.0}, TABLE_II),
    "second": (_load("config/scenarios/second-mismatch.toml"), SECOND),
}


def _scenario(data: dict, seed: int, plant: dict | None = None):
    data = copy.deepcopy(data)
    data["seed"] = seed
    data["plant"].update(plant or {})
    return parse_scenario(data)


def _run(tmp_path, scenario, model: dict):
    path = tmp_path / f"{len(list(tmp_path.iterdir()))}.mcap"
    run_scenario(scenario, parse_config({"model": model}), log_path=path)
    return read_run(path)


def segments(run) -> list[tuple[float, float]]:
    """From one setpoint to the next (the last to the run's end), s."""
    t = np.array([c["t_s"] for c in run.cycles])
    sp = np.array([c["setpoint_m"] for c in run.cycles])
    starts = [float(t[0])] + [float(t[k]) for k in range(1, len(t)) if np.any(sp[k] != sp[k - 1])]
    return list(zip(starts, starts[1:] + [float(t[-1]) + run.config.controller.period_s]))


def _errors_m(run):
    truth = {round(p["t_s"], 6): p["levels_m"] for p in run.plant}
    t = np.array([c["t_s"] for c in run.cycles])
    h = np.array([truth[round(c["t_s"], 6)] for c in run.cycles])
    return t, h[:, [1, 3]] - np.array([c["setpoint_m"] for c in run.cycles])


def iae_mm_s(run) -> list[float]:
    """Per segment: the integral of |h2 - r2| + |h4 - r4| over the plant's true levels, mm s."""
    t, error = _errors_m(run)
    period = run.config.controller.period_s
    return [float(np.abs(error[(t >= a) & (t < b)]).sum() * period * 1e3) for a, b in segments(run)]


def signed_offsets_m(run) -> list[np.ndarray]:
    """Per segment: the mean of the true h2 - r2 and h4 - r4 over the segment's second half, m."""
    t, error = _errors_m(run)
    return [error[(t >= (a + b) / 2.0) & (t < b)].mean(axis=0) for a, b in segments(run)]


def adoptions(run) -> list[dict]:
    return [e for e in run.events if e["kind"] == "adaptation" and e["detail"].startswith("adopted")]


def adopted_outlets_m2(event) -> tuple[float, float]:
    """a2 and a4 as an adoption's event gives them ("a2 6.000 -> 6.623 (+- 0.070) mm^2")."""
    found = [float(m) * 1e-6 for m in re.findall(r"a[24] [0-9.]+ -> ([0-9.]+) \(", event["detail"])]
    assert len(found) == 2, event["detail"]
    return found[0], found[1]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    out = {}
    for name, (data, truth) in MISMATCHES.items():
        for seed in SEEDS:
            tmp = tmp_path_factory.mktemp(f"{name}{seed}")
            scenario = _scenario(data, seed)
            out[name, seed] = {"off": _run(tmp, scenario, {}), "adopt": _run(tmp, scenario, {"adaptation": "adopt"}),
                               "true": _run(tmp, scenario, truth)}
    return out


CASES = [(name, seed) for name in MISMATCHES for seed in SEEDS]


@pytest.mark.parametrize("case", CASES)
def test_the_first_adoption_comes_within_600_s_and_takes_the_plant_near(runs, case):
    run = runs[case]["adopt"]
    truth = MISMATCHES[case[0]][1]
    plant_outlets = truth.get("outlet_areas_m2", run.config.model.outlet_areas_m2)
    found = adoptions(run)
    assert found and found[0]["t_s"] <= 600.0
    first = next(c["model_gamma"] for c in run.cycles if c["t_s"] > found[0]["t_s"])
    assert first == pytest.approx([truth["gamma_a"], truth["gamma_b"]], abs=0.02)
    assert adopted_outlets_m2(found[0]) == pytest.approx((plant_outlets[1], plant_outlets[3]), rel=0.03)
    # later adoptions, in the closed loop's transients, stay near (the controller answers the noise the
    # levels carry, which biases a window's fit by up to ~0.04 in a ratio: docs/adaptation.md)
    used = [c["model_gamma"] for c in run.cycles if c["t_s"] > found[0]["t_s"]]
    assert all(g == pytest.approx([truth["gamma_a"], truth["gamma_b"]], abs=0.05) for g in used)
    assert all(o == pytest.approx((plant_outlets[1], plant_outlets[3]), rel=0.05) for o in map(adopted_outlets_m2, found))
    # every record carries the outlets of the model in use: the configured ones, then each adoption's
    for c in run.cycles:
        before = [e for e in found if e["t_s"] <= c["t_s"]]  # the event is the record's that first runs on it
        expected = adopted_outlets_m2(before[-1]) if before else (6.0e-6, 6.7e-6)
        assert c["model_outlets_m2"] == pytest.approx(expected, abs=1e-9), c["t_s"]  # the event's 3 decimals of mm^2
    # at most one adoption per adaptation period
    times = [e["t_s"] for e in found]
    assert all(b - a >= run.config.model.adaptation_period_s for a, b in zip(times, times[1:]))


@pytest.mark.parametrize("case", CASES)
def test_in_every_segment_after_the_first_adoption_the_iae_is_within_15_percent_of_the_true_model(runs, case):
    adopt_run = runs[case]["adopt"]
    first = adoptions(adopt_run)[0]["t_s"]
    after = [k for k, (a, _) in enumerate(segments(adopt_run)) if a >= first]
    assert after, "a segment starts after the first adoption"
    adopt, true, off = (iae_mm_s(runs[case][m]) for m in ("adopt", "true", "off"))
    assert all(adopt[k] <= 1.15 * true[k] for k in after), (adopt, true)
    assert adopt[after[0]] < off[after[0]]  # and the wrong model's price, paid by off, is paid back


@pytest.mark.parametrize("case", CASES)
def test_in_every_segment_after_the_first_adoption_the_signed_offsets_stay_within_0_1_mm(runs, case):
    run = runs[case]["adopt"]
    first = adoptions(run)[0]["t_s"]
    offsets = [o for (a, _), o in zip(segments(run), signed_offsets_m(run)) if a >= first]
    assert offsets and all(np.all(np.abs(o) <= OFFSET_MAX_M) for o in offsets), offsets


@pytest.mark.parametrize("case", CASES)
def test_the_switch_is_bumpless(runs, case):
    run = runs[case]["adopt"]
    flows = np.array([c["controller_flows_m3s"] for c in run.cycles])
    moves = np.abs(np.diff(flows, axis=0)).max(axis=1)
    t = np.array([c["t_s"] for c in run.cycles])
    at = [int(np.searchsorted(t, e["t_s"])) for e in adoptions(run)]
    # the move into the first step on the new model is no larger than the moves the noise makes anyway
    usual = np.percentile(moves[t[1:] > 100.0], 99)
    assert all(moves[k - 1] <= usual for k in at), (moves[[k - 1 for k in at]], usual)


@pytest.mark.parametrize("name", MISMATCHES)
def test_a_replay_of_an_adapting_run_reproduces_every_command(runs, name):
    from qtsd.tools.replay import replay

    run = runs[name, 0]["adopt"]
    assert adoptions(run)
    report = replay(run)
    assert report.compared == len(run.cycles) and report.differing_cycles == 0


@pytest.mark.parametrize("name", MISMATCHES)
def test_on_a_perfect_model_adopt_costs_at_most_2_percent(tmp_path, name):
    # the mismatch's timeline on a plant that is the model (Table I, gamma 0.25/0.25)
    perfect = {"gamma_a": 0.25, "gamma_b": 0.25, "outlet_areas_m2": [8.5e-6, 6.0e-6, 8.5e-6, 6.7e-6]}
    for seed in SEEDS:
        scenario = _scenario(MISMATCHES[name][0], seed, perfect)
        off = iae_mm_s(_run(tmp_path, scenario, {}))
        adopt = iae_mm_s(_run(tmp_path, scenario, {"adaptation": "adopt"}))
        assert all(a <= 1.02 * o for a, o in zip(adopt, off)), (seed, adopt, off)


def test_the_gain_flipped_plant_is_never_adopted_and_the_gain_alarm_acts_as_without(tmp_path):
    scenario = load_scenario("config/scenarios/wrong-gain-sign.toml")
    off, adopt = _run(tmp_path, scenario, {}), _run(tmp_path, scenario, {"adaptation": "adopt"})
    assert not adoptions(adopt)
    assert all(c["model_gamma"] == [0.25, 0.25] for c in adopt.cycles)
    assert "refuse_sign" in {c["adaptation_advice"] for c in adopt.cycles}

    def raised(run):
        return [e["t_s"] for e in run.events if e["kind"] == "alarm" and "model_gain_mismatch" in e["detail"]]

    assert raised(adopt) and raised(adopt) == raised(off)
    assert [c["output_v"] for c in adopt.cycles] == [c["output_v"] for c in off.cycles]
