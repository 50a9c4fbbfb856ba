"""The operator's model commands (control protocol ``model``: status, freeze, resume, adopt, revert), in-process.

The real runner, control cycle, controller and simulated plant of a dry run, on a virtual clock, driven
cycle by cycle as the daemon drives them: a request is handed to Operator.handle between two cycles (after
the controller's work between cycles), where the daemon serves its control socket. The plant is the
paper's Table II experiment (config/scenarios/paper-table2.toml: plant gammas 0.40/0.35, the model's
0.25/0.25, 0.5 mm noise); its first confident estimate comes at about 300 s (docs/adaptation.md).
The rules are docs/adaptation.md's "Operator control"; the log is read back with the official reader and
replayed (qtsd.tools.replay), which must give every command again.
"""

from __future__ import annotations

import dataclasses

import pytest

from helpers.operator_loop import Loop
from qtsd.config import parse_config
from qtsd.runtime import commands
from qtsd.tools.replay import replay

CONFIGURED = [0.25, 0.25]  # the default model's split (qtsd.config.ModelSection)
PLANT = [0.40, 0.35]
CONFIGURED_OUTLETS = [6.0e-6, 6.7e-6]  # the default model's a2, a4 (Table I; the scenario's plant has them too)


def _model_events(run) -> list[dict]:
    return [e for e in run.events if e["kind"] == "command" and e["data"].get("command") == "model"]


def test_every_model_action_is_refused_with_adaptation_off_naming_the_setting():
    config = parse_config({})
    for action in commands.MODEL_ACTIONS:
        with pytest.raises(ValueError, match=rf'model {action} refused: model.adaptation is "off"'):
            commands.parse({"cmd": "model", "action": action}, config)


def test_the_lqr_refuses_the_model_commands_it_has_no_model_for():
    config = parse_config({"model": {"adaptation": "adopt"}, "controller": {"kind": "lqr"}})
    with pytest.raises(ValueError, match="the LQR estimates nothing"):
        commands.parse({"cmd": "model", "action": "adopt"}, config)


@pytest.mark.parametrize("request_", [{"cmd": "model"}, {"cmd": "model", "action": "adpot"},
                                      {"cmd": "model", "action": "adopt", "now": True}])
def test_a_malformed_model_request_gets_one_sentence_naming_what_is_wrong(request_):
    config = parse_config({"model": {"adaptation": "adopt"}})
    with pytest.raises(ValueError, match="model: (action must be one of status, freeze, resume, adopt, revert|unknown key)"):
        commands.parse(request_, config)


def test_before_an_informative_window_adopt_revert_and_freeze_are_refused_each_with_its_reason(tmp_path):
    loop = Loop(tmp_path / "a.mcap", {"adaptation": "advise"})
    loop.until(8.0)
    assert loop.ask("adopt") == {"ok": False, "error": "model adopt refused: no informative window yet: the model "
                                                      "keeps gamma_a 0.250, gamma_b 0.250"}
    assert "model revert refused: nothing adopted" in loop.ask("revert")["error"]
    assert 'model.adaptation is "advise": nothing is adopted automatically' in loop.ask("freeze")["error"]
    status = loop.ask("status")
    assert status["ok"] and status["advice"] == "none" and status["model_gamma"] == CONFIGURED
    run = loop.close()
    assert _model_events(run) == []  # a refusal changes nothing and logs nothing


@pytest.fixture(scope="module")
def advised(tmp_path_factory):
    """advise: the operator adopts the confident estimate at 320 s, tries again at 360 s, reverts at 600 s."""
    loop = Loop(tmp_path_factory.mktemp("advise") / "advise.mcap", {"adaptation": "advise"})
    replies = {}
    for t_s, action in ((320.0, "adopt"), (360.0, "adopt"), (600.0, "revert")):
        loop.until(t_s)
        replies[t_s] = loop.ask(action)
    loop.until(800.0)
    return replies, loop.close()


def test_adopt_takes_the_confident_estimate_into_the_model_from_the_next_cycle(advised):
    replies, run = advised
    reply = replies[320.0]
    assert reply["ok"], reply
    adopted = reply["model_gamma"]
    assert adopted == pytest.approx(PLANT, abs=0.02) and adopted == reply["estimate"]
    after = [c["model_gamma"] for c in run.cycles if 320.0 < c["t_s"] <= 600.0]
    assert after and all(g == adopted for g in after)
    assert all(c["model_gamma"] == CONFIGURED for c in run.cycles if c["t_s"] <= 320.0)


def test_adopt_is_refused_while_the_estimate_holds_the_model_in_use(advised):
    replies, _ = advised
    assert not replies[360.0]["ok"]
    assert replies[360.0]["error"].startswith("model adopt refused: estimate gamma_a")
    assert "holds the model's" in replies[360.0]["error"]


def test_revert_goes_back_to_the_configured_split(advised):
    replies, run = advised
    assert replies[600.0]["ok"] and replies[600.0]["model_gamma"] == CONFIGURED
    assert all(c["model_gamma"] == CONFIGURED for c in run.cycles if c["t_s"] > 600.0)


def test_status_after_an_adoption_shows_the_outlets_in_use_the_configured_ones_and_the_estimate(advised):
    replies, run = advised
    reply = replies[320.0]
    # the adoption took the estimate's outlets with its split: the model's a2, a4 are the estimate's, which
    # the fit gives near the plant's (Table I's, the configured ones) but not on them
    assert reply["model_outlets_m2"] == reply["outlet_estimate_m2"] != CONFIGURED_OUTLETS
    assert reply["model_outlets_m2"] == pytest.approx(CONFIGURED_OUTLETS, rel=0.05)
    assert reply["configured_outlets_m2"] == CONFIGURED_OUTLETS
    assert all(0.0 < w <= 0.05 * a for w, a in zip(reply["outlet_half_width_m2"], reply["outlet_estimate_m2"]))
    after = [c["model_outlets_m2"] for c in run.cycles if 320.0 < c["t_s"] <= 600.0]
    assert after and all(o == reply["model_outlets_m2"] for o in after)  # what the records say the model used


def test_status_before_any_estimate_has_the_configured_outlets_and_no_outlet_estimate(tmp_path):
    loop = Loop(tmp_path / "s.mcap", {"adaptation": "advise"})
    loop.until(8.0)
    status = loop.ask("status")
    loop.close()
    assert status["model_outlets_m2"] == status["configured_outlets_m2"] == CONFIGURED_OUTLETS
    assert status["outlet_estimate_m2"] is None and status["outlet_half_width_m2"] is None


def test_revert_puts_the_configured_outlets_back_and_a_second_revert_is_refused(advised):
    replies, run = advised
    assert replies[600.0]["model_outlets_m2"] == CONFIGURED_OUTLETS
    assert all(c["model_outlets_m2"] == CONFIGURED_OUTLETS for c in run.cycles if c["t_s"] > 600.0)


def test_qtsd_ctl_model_prints_the_outlets_in_use_the_configured_ones_and_the_estimate_in_mm2(advised):
    from qtsd.cli.ctl import format_model

    replies, _ = advised
    reply = replies[320.0]
    (a2, a4), (e2, e4) = ([v * 1e6 for v in reply[k]] for k in ("model_outlets_m2", "outlet_estimate_m2"))
    w2, w4 = (w * 1e6 for w in reply["outlet_half_width_m2"])
    lines = format_model(reply).splitlines()
    assert f"  outlets in use a2 {a2:.3f}, a4 {a4:.3f} mm^2 (configured: a2 6.000, a4 6.700 mm^2)" in lines
    assert f"  outlets est.   a2 {e2:.3f} +- {w2:.3f}, a4 {e4:.3f} +- {w4:.3f} mm^2 (95 %)" in lines
    assert "  outlets in use a2 6.000, a4 6.700 mm^2 (configured: a2 6.000, a4 6.700 mm^2)" in \
        format_model(replies[600.0]).splitlines()


def test_the_model_command_events_carry_the_outlets_before_and_after(advised):
    replies, run = advised
    adopt, revert = _model_events(run)
    outlets = replies[320.0]["model_outlets_m2"]
    d = adopt["data"]
    assert [d["a2_before_m2"], d["a4_before_m2"]] == CONFIGURED_OUTLETS and [d["a2_m2"], d["a4_m2"]] == outlets
    assert [d["a2_half_width_m2"], d["a4_half_width_m2"]] == replies[320.0]["outlet_half_width_m2"]
    r = revert["data"]
    assert [r["a2_before_m2"], r["a4_before_m2"]] == outlets and [r["a2_m2"], r["a4_m2"]] == CONFIGURED_OUTLETS
    assert "a2_half_width_m2" not in r  # the configured outlets have no interval
    # the sentence names the outlets that changed, in mm^2
    a2, a4 = (a * 1e6 for a in outlets)
    assert f"; a2 6.000 -> {a2:.3f}, a4 6.700 -> {a4:.3f} mm^2 (+- " in adopt["detail"]
    assert f"; a2 {a2:.3f} -> 6.000, a4 {a4:.3f} -> 6.700 mm^2" in revert["detail"]


@pytest.fixture(scope="module")
def outlets_only(tmp_path_factory):
    """advise, the model's split the plant's own (0.40/0.35) and its a2 wrong (8.0 mm^2 against 6.0): the
    reviewer's case, an adoption that changes the outlets only. The closed loop on the right split moves
    too little for a confident estimate (its fits stay at gamma_a +- 0.036, above 0.03, up to 960 s), so the
    estimator's standing estimate is made the one it would give with the split exactly right: its own fit,
    with the configured split and its outlets. Adopt at 320 s, status at 324 s, revert at 328 s, revert
    again at 332 s."""
    model = {"adaptation": "advise", "gamma_a": 0.40, "gamma_b": 0.35, "outlet_areas_m2": [8.5e-6, 8.0e-6, 8.5e-6, 6.7e-6]}
    loop = Loop(tmp_path_factory.mktemp("outlets") / "outlets.mcap", model)
    loop.until(320.0)
    estimator = loop.runner.operator.controller._split
    fit = estimator.standing
    assert fit is not None and fit.outlet_areas_m2 is not None
    estimator.standing = dataclasses.replace(fit, gamma_a=0.40, gamma_b=0.35, half_width_a=0.01, half_width_b=0.01,
                                             outlet_half_widths_m2=(0.1e-6, 0.1e-6))
    replies = {}
    for t_s, action in ((320.0, "adopt"), (324.0, "status"), (328.0, "revert"), (332.0, "revert")):
        loop.until(t_s)
        replies[(t_s, action)] = loop.ask(action)
    return replies, estimator.standing, loop.close()


def test_after_an_adoption_of_the_outlets_only_status_shows_them_and_revert_puts_them_back(outlets_only):
    replies, estimate, run = outlets_only
    adopted = replies[(320.0, "adopt")]
    assert adopted["ok"], adopted
    status = replies[(324.0, "status")]
    assert status["model_gamma"] == status["configured_gamma"] == [0.40, 0.35]  # the split did not change
    assert status["model_outlets_m2"] == list(estimate.outlet_areas_m2) != status["configured_outlets_m2"]
    assert status["configured_outlets_m2"] == [8.0e-6, 6.7e-6]
    reverted = replies[(328.0, "revert")]
    assert reverted["ok"], reverted  # the split is the configured one, the outlets are not: revert is due
    assert reverted["model_outlets_m2"] == [8.0e-6, 6.7e-6] and reverted["model_gamma"] == [0.40, 0.35]
    assert all(c["model_outlets_m2"] == [8.0e-6, 6.7e-6] for c in run.cycles if c["t_s"] > 328.0)
    again = replies[(332.0, "revert")]  # now both are the configured ones
    assert again == {"ok": False, "error": "model revert refused: nothing adopted, the model has the configured "
                                           "split gamma_a 0.400, gamma_b 0.350 and outlets a2 8.000, a4 6.700 mm^2"}


def test_an_outlets_only_adoption_s_events_name_the_outlets(outlets_only):
    _, estimate, run = outlets_only
    adopt, revert = _model_events(run)
    a2, a4 = (a * 1e6 for a in estimate.outlet_areas_m2)
    assert adopt["detail"].startswith("model adopt: the model's gamma_a 0.400 -> 0.400, gamma_b 0.350 -> 0.350 "
                                      f"(+- 0.010, +- 0.010, 95 %); a2 8.000 -> {a2:.3f}, a4 6.700 -> {a4:.3f} mm^2")
    assert revert["detail"].startswith(f"model revert: the model's gamma_a 0.400 -> 0.400, gamma_b 0.350 -> 0.350; "
                                       f"a2 {a2:.3f} -> 8.000, a4 {a4:.3f} -> 6.700 mm^2")
    assert [revert["data"]["a2_m2"], revert["data"]["a4_m2"]] == [8.0e-6, 6.7e-6]


def test_a_replay_of_the_outlets_only_run_gives_every_command_and_names_the_adoption_its_estimate_refuses(outlets_only):
    """The log holds the operator's adoption of an estimate the test set by hand: the replay's own estimator
    (on the same levels) is not confident, so the replay says the daemon accepted what it refuses, and takes
    the log's adopted outlets so that every command after it is compared on the daemon's model."""
    from qtsd.tools.replay import format_report

    _, estimate, run = outlets_only
    report = replay(run)
    assert report.model_commands == 2  # the adopt and the first revert (a refusal logs nothing)
    assert report.compared == len(run.cycles) and report.differing_cycles == 0, report
    ((t_s, action, why),) = report.model_refusals
    assert (t_s, action) == (320.0, "adopt") and why.startswith("model adopt refused: estimate gamma_a ")
    assert "not confident" in why and why.endswith("; the log's adoption taken")
    assert not report.reproduced  # the commands are, the estimator's decision is not: the verdict says NOT
    replayed = {r["t_s"]: r["model_outlets_m2"] for r in report.replayed}
    assert all(replayed[c["t_s"]] == c["model_outlets_m2"] for c in run.cycles)  # the adopted outlets, then back
    assert {tuple(replayed[t]) for t in replayed if 320.0 < t <= 328.0} == {tuple(estimate.outlet_areas_m2)}
    text = format_report(report)
    assert "model adopt at t = 320 s: accepted by the daemon, refused in the replay" in text
    assert f"determinism check: NOT reproduced: {len(run.cycles)} of {len(run.cycles)} commands within" in text


def test_each_accepted_model_command_is_an_event_with_the_split_before_and_after(advised):
    replies, run = advised
    adopt, revert = _model_events(run)
    a = replies[320.0]["model_gamma"]
    assert adopt["t_s"] == 320.0 and adopt["data"]["action"] == "adopt"
    assert (adopt["data"]["gamma_a_before"], adopt["data"]["gamma_b_before"]) == (0.25, 0.25)
    assert [adopt["data"]["gamma_a"], adopt["data"]["gamma_b"]] == a
    assert adopt["data"]["gamma_a_half_width"] == replies[320.0]["half_width"][0]
    assert revert["data"]["action"] == "revert" and [revert["data"]["gamma_a"], revert["data"]["gamma_b"]] == CONFIGURED
    assert [revert["data"]["gamma_a_before"], revert["data"]["gamma_b_before"]] == a
    assert adopt["detail"].startswith("model adopt: the model's gamma_a 0.250 -> ")


def test_a_replay_of_the_log_gives_every_command_again_with_the_operators_model_commands(advised):
    _, run = advised
    report = replay(run)
    assert report.model_commands == 2 and report.reproduced, report
    # and the model commands are what makes it so: without their events the replay's commands differ
    run.messages = [(topic, m) for topic, m in run.messages
                    if not (topic == "/qtsd/event" and m["kind"] == "command")]
    assert replay(run).differing_cycles > 0


@pytest.fixture(scope="module")
def adopting(tmp_path_factory):
    """adopt: frozen from the start, resumed at 336 s, reverted at 800 s; statuses along the way (the
    estimate is confident from the fit at 300 s to the one at 380 s (a fit every 40 s), then the loop on the configured model moves too little)."""
    loop = Loop(tmp_path_factory.mktemp("adopt") / "adopt.mcap", {"adaptation": "adopt"})
    replies = {}
    for t_s, action in ((0.0, "freeze"), (0.0, "freeze"), (332.0, "status"), (336.0, "resume"), (800.0, "revert"),
                        (804.0, "status"), (1200.0, "status")):
        loop.until(t_s)
        replies[(t_s, action)] = loop.ask(action)
    return replies, loop.close()


def test_frozen_nothing_is_adopted_while_the_estimator_runs_on_and_advises(adopting):
    replies, run = adopting
    assert replies[(0.0, "freeze")]["ok"] and replies[(0.0, "freeze")]["frozen"]
    status = replies[(332.0, "status")]
    assert status["frozen"] and status["advice"] == "adopt" and status["model_gamma"] == CONFIGURED
    frozen = [c for c in run.cycles if c["t_s"] <= 336.0]
    assert all(c["model_gamma"] == CONFIGURED for c in frozen)
    assert any(c["adaptation_advice"] == "adopt" for c in frozen)


def test_resume_lets_the_next_fit_adopt(adopting):
    replies, run = adopting
    assert replies[(336.0, "resume")]["ok"] and not replies[(336.0, "resume")]["frozen"]
    changed = next(c["t_s"] for c in run.cycles if c["t_s"] > 336.0 and c["model_gamma"] != CONFIGURED)
    assert changed <= 336.0 + 44.0  # a fit every 40 s: the first after the resume adopts
    assert [c["model_gamma"] for c in run.cycles if c["t_s"] == changed][0] == pytest.approx(PLANT, abs=0.02)


def test_revert_with_adopt_freezes_so_the_same_estimate_is_not_adopted_again(adopting):
    replies, run = adopting
    assert replies[(800.0, "revert")]["ok"] and replies[(804.0, "status")]["frozen"]
    assert "automatic adoption frozen" in replies[(800.0, "revert")]["done"]
    assert replies[(1200.0, "status")]["model_gamma"] == CONFIGURED
    assert all(c["model_gamma"] == CONFIGURED for c in run.cycles if c["t_s"] > 800.0)


def test_freeze_twice_says_so_and_every_accepted_command_is_an_event(adopting):
    replies, run = adopting
    assert replies[(0.0, "freeze")]["done"].startswith("model freeze: already frozen")
    actions = [e["data"]["action"] for e in _model_events(run)]
    assert actions == ["freeze", "freeze", "resume", "revert"]


def test_a_replay_of_an_adopting_run_with_freeze_resume_and_revert_gives_every_command_again(adopting):
    _, run = adopting
    report = replay(run)
    assert report.model_commands == 4 and report.reproduced, report


def test_qtsd_ctl_offers_the_actions_the_protocol_takes():
    from qtsd.cli.ctl import MODEL_ACTIONS  # the client's own copy: it loads neither numpy nor pydantic

    assert MODEL_ACTIONS == commands.MODEL_ACTIONS


def test_an_operators_adoption_starts_the_adaptation_period_again(tmp_path):
    """adopt, frozen; the operator adopts at 308 s, reverts at 312 s and resumes at 316 s. The fits after it
    advise adopting (the model is the configured one again, the estimate still confident), and nothing is
    adopted until model.adaptation_period_s (300 s) after the operator's last switch."""
    loop = Loop(tmp_path / "p.mcap", {"adaptation": "adopt"})
    loop.until(0.0)
    loop.ask("freeze")
    loop.until(308.0)
    assert loop.ask("adopt")["model_gamma"] != CONFIGURED
    loop.until(312.0)
    assert loop.ask("revert")["model_gamma"] == CONFIGURED
    loop.until(316.0)
    assert loop.ask("resume")["period_left_s"] == pytest.approx(300.0 - 4.0, abs=4.0)
    loop.until(700.0)
    run = loop.close()
    waiting = [c for c in run.cycles if 316.0 < c["t_s"] < 608.0]
    assert any(c["adaptation_advice"] == "adopt" for c in waiting)  # automatic adoption would, but for the period
    assert all(c["model_gamma"] == CONFIGURED for c in waiting)


def test_a_daemon_that_starts_again_starts_on_the_configured_split_not_frozen(tmp_path):
    """What the operator did lives in the running controller (docs/adaptation.md): a new one, as a restarted
    daemon builds, has none of it."""
    loop = Loop(tmp_path / "a.mcap", {"adaptation": "adopt"})
    loop.until(0.0)
    assert loop.ask("freeze")["frozen"]
    loop.close()
    again = Loop(tmp_path / "b.mcap", {"adaptation": "adopt"})
    status = again.ask("status")
    again.close()
    assert status["frozen"] is False and status["model_gamma"] == CONFIGURED
