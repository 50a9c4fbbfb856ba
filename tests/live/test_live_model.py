"""The model's adaptation on the live page, in Debian's chromium: what the page shows and its model buttons.

A daemon on the paper's Table II plant (config/scenarios/paper-table2.toml: gammas 0.40/0.35 against the
model's 0.25/0.25, 0.5 mm noise) with ``model.adaptation = "adopt"``, frozen by the operator from the
start (so nothing is adopted but what the page adopts); `qtsd live --allow-control` beside it. The buttons send the control protocol's ``model`` command through the daemon's socket, as `qtsd ctl
model` does (docs/adaptation.md, "Operator control"). An identification experiment keeps the pumps stepping
(their flows changed every 40 s), so the estimate stays confident and away from the model for as long as
the test needs it: on the closed loop alone it is so for ~140 s of plant time only. A refusal shows the
daemon's own reason; a page without --allow-control has no buttons.
"""

from __future__ import annotations

import re
import shutil

import pytest

from helpers.live_harness import LiveProcess, followed_to_end, start_browser, write_token
from helpers.operator_loop import rotated_adapting_run
from helpers.service_harness import ROOT, DaemonProcess

SCENARIO = ROOT / "config" / "scenarios" / "paper-table2.toml"
FLOWS = [(5e-6, 6e-6), (7e-6, 4.5e-6), (4.5e-6, 5e-6), (6e-6, 7e-6), (7e-6, 6e-6), (5e-6, 4.5e-6)]
# 70 steps of 40 s (a request is at most 4096 bytes): 2800 s of plant time, 56 s at speed 50
STEPS = [{"flows_m3s": list(FLOWS[(5 * i) % 6] if i % 2 else FLOWS[i % 6]), "hold_s": 40.0} for i in range(70)]


@pytest.fixture(scope="module")
def frozen_adopting(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("live-model")
    token = write_token(tmp / "token")
    config = tmp / "adopt.toml"
    config.write_text('[model]\nadaptation = "adopt"\n')
    daemon = DaemonProcess(tmp, config=str(config), scenario=str(SCENARIO), speed=50.0, log_dir=tmp / "logs")
    lives = []
    try:
        daemon.wait_ready(60)
        assert daemon.ctl({"cmd": "model", "action": "freeze"})["ok"]
        started = daemon.ctl({"cmd": "experiment", "name": "gamma-steps", "steps": STEPS})
        assert started["ok"], started
        lives.append(LiveProcess(tmp, "--log-dir", str(tmp / "logs"), "--allow-control", "--token-file",
                                 str(tmp / "token"), "--socket", str(daemon.socket)))
        lives.append(LiveProcess(tmp, "--log-dir", str(tmp / "logs")))  # read-only
        for live in lives:
            live.wait_for(lambda s: s["last"], 60, "a first cycle")
        yield daemon, lives[0], lives[1], token
    finally:
        for live in lives:
            live.stop()
        daemon.kill()


@pytest.fixture(scope="module")
def browser():
    b = start_browser()
    yield b
    b.quit()


def _text(browser, element_id: str) -> str:
    return browser.execute_script(f'const e = document.getElementById("{element_id}"); return e ? e.textContent : ""')


def _hidden(browser, element_id: str) -> bool:
    """Not shown: the element or a parent has the hidden attribute (the page's stylesheet hides them)."""
    return browser.execute_script(f'return document.getElementById("{element_id}").offsetParent === null')


def _click(browser, selector: str) -> None:
    browser.execute_script(f"document.querySelector('{selector}').click()")


@pytest.mark.slow
def test_the_page_shows_the_estimate_and_its_buttons_adopt_revert_and_resume_through_the_daemon(browser, frozen_adopting):
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    daemon, live, _, token = frozen_adopting
    browser.get(live.http + "/")
    wait = WebDriverWait(browser, 60, poll_frequency=0.2)
    wait.until(lambda b: _text(b, "banner").startswith("live"))
    assert not _hidden(browser, "model-control")
    assert _text(browser, "model").endswith("; adoption FROZEN by the operator")
    wait.until(lambda b: "; advice adopt;" in _text(b, "model"))  # a confident estimate away from the model
    assert " in use; estimate γa 0." in _text(browser, "model")
    browser.find_element(By.ID, "token").send_keys(token)
    _click(browser, 'button[data-model="adopt"]')
    wait.until(lambda b: _text(b, "control-reply") != "…" and _text(b, "control-reply"))
    assert _text(browser, "control-reply").startswith("accepted: model adopt: the model's gamma_a 0.250 -> 0.")
    status = daemon.ctl({"cmd": "model", "action": "status"})
    adopted = status["model_gamma"]
    # near the plant's 0.40/0.35: adoption asks for 95 % half-widths of at most 0.03 (docs/adaptation.md); with
    # the outlets estimated too the closed loop's estimate of gamma_b has been 0.021 off
    assert adopted != [0.25, 0.25] and abs(adopted[0] - 0.40) <= 0.03 and abs(adopted[1] - 0.35) <= 0.03
    # the next cycle's record carries the split and outlets in use, and so does the page, in mm² as qtsd ctl
    # model status prints them (a2 6.042, a4 6.657 mm^2); the estimate's outlets with their 95 % half-widths
    a2, a4 = (a * 1e6 for a in status["model_outlets_m2"])
    assert status["model_outlets_m2"] != [6.0e-6, 6.7e-6]  # the adoption took the estimate's outlets too
    wait.until(lambda b: _text(b, "model").startswith(f"γa {adopted[0]:.3f}, γb {adopted[1]:.3f}, outlets a2 {a2:.3f}, "
                                                      f"a4 {a4:.3f} mm² in use; "))
    assert re.search(r"; estimate γa 0\.\d{3} ± 0\.\d{3}, γb 0\.\d{3} ± 0\.\d{3}, outlets a2 \d\.\d{3} ± 0\.\d{3}, "
                     r"a4 \d\.\d{3} ± 0\.\d{3} mm²; advice ", _text(browser, "model")), _text(browser, "model")
    _click(browser, 'button[data-model="revert"]')
    wait.until(lambda b: _text(b, "control-reply").startswith("accepted: model revert"))
    assert daemon.ctl({"cmd": "model", "action": "status"})["model_gamma"] == [0.25, 0.25]
    wait.until(lambda b: _text(b, "model").startswith("γa 0.250, γb 0.250, outlets a2 6.000, a4 6.700 mm² in use"))
    _click(browser, 'button[data-model="revert"]')  # nothing adopted now: the daemon's reason, on the page
    wait.until(lambda b: _text(b, "control-reply").startswith("refused (409)"))
    assert "model revert refused: nothing adopted" in _text(browser, "control-reply")
    _click(browser, 'button[data-model="resume"]')
    wait.until(lambda b: _text(b, "control-reply").startswith("accepted: model resume: adopting again"))
    wait.until(lambda b: _text(b, "model").endswith("; adopting"))
    assert not daemon.ctl({"cmd": "model", "action": "status"})["frozen"]


@pytest.mark.slow
def test_a_read_only_page_shows_the_model_but_has_no_model_buttons(browser, frozen_adopting):
    from selenium.webdriver.support.ui import WebDriverWait

    _, _, read_only, _ = frozen_adopting
    browser.get(read_only.http + "/")
    wait = WebDriverWait(browser, 60, poll_frequency=0.2)
    wait.until(lambda b: " in use; " in _text(b, "model"))
    assert _hidden(browser, "model-control") and _hidden(browser, "control")


def test_the_pages_state_follows_the_operators_freeze_resume_and_revert_in_a_log_whose_records_do_not_say_it(tmp_path):
    """A log from before the record's ``adaptation_frozen``: the page's state has it from the run's model
    commands, as the controller has it (a revert freezes with adopt, not with advise; a new run starts
    unfrozen)."""
    import time

    from qtsd.config import parse_config
    from qtsd.live.follow import LogFile, LogMessage
    from qtsd.live.state import LiveState
    from qtsd.recording.reader import read_run
    from qtsd.scenario import parse_scenario
    from qtsd.sim.dry_run import run_scenario

    config = parse_config({"model": {"adaptation": "adopt"}})
    run_scenario(parse_scenario({"duration_s": 8.0}), config, log_path=tmp_path / "r.mcap")
    record = read_run(tmp_path / "r.mcap").cycles[-1]
    assert record.pop("adaptation_frozen") is False  # as such a log has it: not said
    state = LiveState(control=True)

    def message(topic, record):
        return LogMessage(topic, time.time_ns(), b"{}", record, time.time())

    def frozen_after(action):
        state.on_message(message("/qtsd/event", {"t_s": 1.0, "kind": "command", "detail": f"model {action}",
                                                 "data": {"command": "model", "action": action}}))
        state.on_message(message("/qtsd/cycle", dict(record)))
        return state.snapshot()["last"]["adaptation_frozen"]

    for run, adaptation in (("a", "adopt"), ("b", "advise")):
        c = config.model_copy(update={"model": config.model.model_copy(update={"adaptation": adaptation})})
        state.on_file(LogFile(tmp_path / "r.mcap", run, {}, c, {}))
        state.on_message(message("/qtsd/cycle", dict(record)))
        assert state.snapshot()["last"]["adaptation_frozen"] is False  # a new run: not frozen
        if adaptation == "adopt":
            assert [frozen_after(a) for a in ("freeze", "resume", "adopt", "revert", "resume")] == \
                [True, False, False, True, False]
        else:
            assert frozen_after("revert") is False


@pytest.fixture(scope="module")
def rotated(tmp_path_factory):
    """An adapting run rotated every 200 s (tests/helpers/operator_loop.py): adopted at 304 s, reverted (frozen)
    at 440 s, resumed at 700 s, adopted again at 744 s, frozen at 1000 s; its last file, with cycles from 1204 s,
    holds no model command."""
    return rotated_adapting_run(tmp_path_factory.mktemp("rotated") / "logs")


def _attached_to(path):
    """The page's state after following ``path`` from its start, as qtsd live does one file (LogFollower)."""
    return followed_to_end(path).snapshot()


def test_a_page_that_attaches_to_a_later_file_has_the_freeze_and_the_model_from_the_records(rotated):
    files = rotated.files()
    frozen = _attached_to(files[6])  # 1204-1400 s: frozen at 1000 s, in an earlier file
    assert not [e for e in frozen["events"] if e["kind"] == "command"]
    last, logged = frozen["last"], rotated.run.cycles[-1]
    assert last["adaptation_frozen"] is True
    assert last["model_gamma"] == logged["model_gamma"] != [0.25, 0.25]
    assert last["model_outlets_m2"] == logged["model_outlets_m2"]
    assert last["outlet_estimate_m2"] == logged["outlet_estimate_m2"] and last["outlet_half_width_m2"]
    resumed = _attached_to(files[3])  # 604-800 s: frozen by the revert at 440 s, resumed at 700 s in this one
    assert resumed["last"]["adaptation_frozen"] is False
    reverted = _attached_to(files[2])  # 404-600 s: its last record frozen (the revert at 440 s froze adoption)
    assert reverted["last"]["adaptation_frozen"] is True and reverted["last"]["model_gamma"] == [0.25, 0.25]


@pytest.mark.slow
def test_the_page_on_a_later_file_says_frozen_shows_the_outlets_and_splits_the_pumps_by_the_configured_split(
        browser, rotated, tmp_path):
    """qtsd live attached to the run while its seventh file (from 1204 s) is the newest: the freeze (at 1000 s)
    is in no message it reads. The rig splits each pump's flow by the configured split (γa 0.25 to T4, docs/live.md),
    as the pump story does, while the model line says the adopted one."""
    logs = tmp_path / "logs"
    shutil.copytree(rotated.path, logs)
    for f in sorted(logs.glob("run-*/qtsd-*.mcap"))[7:]:  # the file the run's close began: not yet written
        f.unlink()
    live = LiveProcess(tmp_path, "--log-dir", str(logs))
    try:
        state = live.wait_for(lambda s: s if s["last"] and s["last"]["t_s"] == 1400.0 else None, 60, "the last cycle")
        browser.get(live.http + "/")
        from selenium.webdriver.support.ui import WebDriverWait

        WebDriverWait(browser, 60, poll_frequency=0.2).until(lambda b: " in use; " in _text(b, "model"))
        text = _text(browser, "model")
        last = state["last"]
        (g_a, g_b), (a2, a4) = last["model_gamma"], (a * 1e6 for a in last["model_outlets_m2"])
        assert text.startswith(f"γa {g_a:.3f}, γb {g_b:.3f}, outlets a2 {a2:.3f}, a4 {a4:.3f} mm² in use; "), text
        assert text.endswith("; adoption FROZEN by the operator"), text
        q_a, q_b = last["pump_flow_m3s"]
        assert _text(browser, "inflow-T4") == f"{q_a * 0.25 * 1e6:.2f} ml/s from A"
        assert _text(browser, "inflow-T1") == f"{q_a * 0.75 * 1e6:.2f} ml/s from A"
        assert _text(browser, "inflow-T2") == f"{q_b * 0.25 * 1e6:.2f} ml/s from B"
        assert f"{q_a * g_a * 1e6:.2f}" != f"{q_a * 0.25 * 1e6:.2f}"  # the adopted split would say otherwise
    finally:
        live.stop()
