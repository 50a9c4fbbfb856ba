"""model.adaptation = "advise" in the closed loop: the paper's Table II experiment
(config/scenarios/paper-table2.toml: plant gammas 0.40/0.35, the model's 0.25/0.25, Table I's outlets
for both, 0.5 mm noise).

What a user notices: the log carries an estimate whose interval holds the plant's true split, the
events say what adoption would change, and the pumps get exactly what they get with adaptation off.
"""

from __future__ import annotations

import re

import pytest

from qtsd.config import parse_config
from qtsd.recording.reader import read_run
from qtsd.scenario import load_scenario
from qtsd.sim.dry_run import run_scenario

TRUE_GAMMA = (0.40, 0.35)  # the scenario's [plant]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    scenario = load_scenario("config/scenarios/paper-table2.toml")
    logs = {}
    for mode in ("off", "advise"):
        path = tmp_path_factory.mktemp(mode) / "run.mcap"
        run_scenario(scenario, parse_config({"model": {"adaptation": mode}}), log_path=path)
        logs[mode] = read_run(path)
    return logs


def test_advice_changes_no_command(runs):
    off, advise = runs["off"].cycles, runs["advise"].cycles
    assert len(off) == len(advise)
    assert [c["controller_flows_m3s"] for c in off] == [c["controller_flows_m3s"] for c in advise]
    assert [c["output_v"] for c in off] == [c["output_v"] for c in advise]


def test_the_logged_estimate_holds_the_true_split_and_is_confident_within_600_s(runs):
    cycles = runs["advise"].cycles
    estimated = [c for c in cycles if "split_estimate" in c]  # left out until the first informative window
    assert estimated and estimated[0]["t_s"] <= 600.0
    # each fit once (the record repeats the standing one); two 95 % intervals hold jointly about 90 % of
    # the time, so a miss now and then is the interval's honesty, a bias would be most of them
    fits = {tuple(c["split_estimate"]): c for c in estimated}.values()
    holds = [abs(c["split_estimate"][0] - TRUE_GAMMA[0]) <= c["split_half_width"][0]
             and abs(c["split_estimate"][1] - TRUE_GAMMA[1]) <= c["split_half_width"][1] for c in fits]
    assert len(holds) >= 10 and sum(holds) >= 0.8 * len(holds), holds
    assert all(abs(c["split_estimate"][i] - TRUE_GAMMA[i]) <= 2.0 * c["split_half_width"][i]
               for c in fits for i in (0, 1))
    # the outlets' estimate rides along (the plant's are Table I's, the model's): its intervals hold them as often
    outlets = [c["outlet_estimate_m2"] + c["outlet_half_width_m2"] for c in fits]
    held = [abs(a2 - 6.0e-6) <= w2 and abs(a4 - 6.7e-6) <= w4 for a2, a4, w2, w4 in outlets]
    assert len(held) == len(holds) and sum(held) >= 0.8 * len(held), held
    assert all(c["model_outlets_m2"] == [6.0e-6, 6.7e-6] for c in cycles)  # advise never changes the model
    first_adopt = next(c for c in cycles if c["adaptation_advice"] == "adopt")
    assert first_adopt["t_s"] <= 600.0
    # with adaptation off, nothing of it is logged
    assert not any(k in c for c in runs["off"].cycles
                   for k in ("split_estimate", "model_gamma", "outlet_estimate_m2", "model_outlets_m2"))
    assert all(c.get("adaptation_advice") is None for c in runs["off"].cycles)


def test_each_change_of_advice_is_an_event_saying_what_adoption_would_change(runs):
    events = [e for e in runs["advise"].events if e["kind"] == "adaptation"]
    changed = [c for c in runs["advise"].cycles if c.get("adaptation_changed")]
    assert [e["detail"] for e in events] == [c["adaptation_changed"] for c in changed]
    adopt = next(e["detail"] for e in events if e["detail"].startswith("adoption would change"))
    # from the model's split to one near the truth
    found = re.match(r"adoption would change the model's gamma_a 0\.250, gamma_b 0\.250, a2 6\.000 mm\^2, "
                     r"a4 6\.700 mm\^2 to gamma_a ([0-9.]+), gamma_b ([0-9.]+), a2 ([0-9.]+) mm\^2, a4 ([0-9.]+) mm\^2 "
                     r"\(estimate", adopt)
    assert found, adopt
    assert float(found[1]) == pytest.approx(TRUE_GAMMA[0], abs=0.02)
    assert float(found[2]) == pytest.approx(TRUE_GAMMA[1], abs=0.02)
    # the plant's outlets are the model's (Table I): the estimate says so within 3 %
    assert float(found[3]) == pytest.approx(6.0, rel=0.03) and float(found[4]) == pytest.approx(6.7, rel=0.03)
    assert not any(e["kind"] == "adaptation" for e in runs["off"].events)


def test_a_replay_of_an_advising_run_reproduces_every_command(runs):
    from qtsd.tools.replay import replay

    report = replay(runs["advise"])
    assert report.compared == len(runs["advise"].cycles) and report.differing_cycles == 0
