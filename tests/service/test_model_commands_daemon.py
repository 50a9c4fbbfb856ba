"""`qtsd ctl model status|freeze|resume|adopt|revert` as the operator types it, to `qtsd run` on the simulated plant.

The plant is the paper's Table II experiment (config/scenarios/paper-table2.toml: gammas 0.40/0.35 against
the model's 0.25/0.25, 0.5 mm noise); the daemon runs with ``model.adaptation = "advise"``, so nothing is
adopted but what the operator adopts. The rules are docs/adaptation.md's "Operator control": one sentence
for each refusal, the model switched between two cycles, each command an event with the split before and
after, and `qtsd replay` of the log giving every command again, the operator's model commands included.
"""

from __future__ import annotations

import os
import sys
import time

import pytest

from helpers import warm
from helpers.service_harness import ROOT, events_of, read_log

SCENARIO = ROOT / "config" / "scenarios" / "paper-table2.toml"


def _qtsd(*args):
    return warm.run([sys.executable, "-m", "qtsd.cli", *map(str, args)], capture_output=True, text=True,
                          env=dict(os.environ, PYTHONPATH=str(ROOT)), timeout=60)


def _refused(out, words: str) -> None:
    """One line on stderr, naming the reason; no traceback; a failing exit status."""
    assert out.returncode != 0 and words in out.stderr, out.stderr
    assert "Traceback" not in out.stderr and len(out.stderr.strip().splitlines()) == 1, out.stderr


def _wait_advice(d, verdict: str, timeout_s: float = 90.0) -> dict:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        status = d.ctl({"cmd": "model", "action": "status"})
        if status.get("advice") == verdict:
            return status
        time.sleep(0.05)
    raise AssertionError(f"advice {verdict} never came: {status}")


@pytest.mark.slow
def test_the_operator_adopts_and_reverts_the_estimate_through_qtsd_ctl_and_the_replay_gives_it_all_again(
        daemon_factory, tmp_path):
    from qtsd.recording.reader import read_run

    config = tmp_path / "advise.toml"
    config.write_text('[model]\nadaptation = "advise"\n')
    d = daemon_factory(config=config, scenario=SCENARIO, speed=50)
    d.wait_ready()
    _refused(_qtsd("ctl", "--socket", d.socket, "model", "adopt"), "model adopt refused: no informative window yet")
    _refused(_qtsd("ctl", "--socket", d.socket, "model", "revert"), "model revert refused: nothing adopted")
    _refused(_qtsd("ctl", "--socket", d.socket, "model", "freeze"), 'model.adaptation is "advise"')

    _wait_advice(d, "adopt")
    out = _qtsd("ctl", "--socket", d.socket, "model", "adopt")
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith("ok: model adopt: the model's gamma_a 0.250 -> 0.")
    out = _qtsd("ctl", "--socket", d.socket, "model", "status")
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert lines[0] == "model.adaptation advise: advising only"
    in_use = lines[1].split()
    assert in_use[:3] == ["model", "in", "use"] and abs(float(in_use[4].rstrip(",")) - 0.40) < 0.02
    assert abs(float(in_use[6]) - 0.35) < 0.02 and lines[1].endswith("(configured: gamma_a 0.250, gamma_b 0.250)")
    # the adoption took the estimate's outlets too (the plant's are Table I's, the configured ones): in mm^2
    assert lines[2].startswith("  outlets in use a2 ") and lines[2].endswith("(configured: a2 6.000, a4 6.700 mm^2)")
    outlets = lines[2].split()
    assert abs(float(outlets[4].rstrip(",")) - 6.0) < 0.3 and abs(float(outlets[6]) - 6.7) < 0.3
    adopted_at = d.ctl({"cmd": "status"})["t_s"]
    d.wait_plant_time(adopted_at + 40)
    out = _qtsd("ctl", "--socket", d.socket, "model", "revert")
    assert out.returncode == 0 and "model revert: the model's gamma_a 0." in out.stdout, out.stderr
    assert "model in use   gamma_a 0.250, gamma_b 0.250" in out.stdout
    assert "outlets in use a2 6.000, a4 6.700 mm^2 (configured: a2 6.000, a4 6.700 mm^2)" in out.stdout
    d.wait_plant_time(d.ctl({"cmd": "status"})["t_s"] + 40)
    assert d.stop() < 2.0

    log = read_log(d.log)
    adopt, revert = [e for e in events_of(log, "command") if e["data"]["command"] == "model"]
    new = [adopt["data"]["gamma_a"], adopt["data"]["gamma_b"]]
    assert adopt["data"]["action"] == "adopt" and [adopt["data"]["gamma_a_before"], adopt["data"]["gamma_b_before"]] \
        == [0.25, 0.25]
    assert revert["data"]["action"] == "revert" and [revert["data"]["gamma_a"], revert["data"]["gamma_b"]] == [0.25, 0.25]
    assert [revert["data"]["a2_m2"], revert["data"]["a4_m2"]] == [6.0e-6, 6.7e-6]
    assert [revert["data"]["a2_before_m2"], revert["data"]["a4_before_m2"]] == [adopt["data"]["a2_m2"],
                                                                                adopt["data"]["a4_m2"]]
    cycles = log["/qtsd/cycle"]
    assert {tuple(c["model_gamma"]) for c in cycles if adopt["t_s"] < c["t_s"] < revert["t_s"]} == {tuple(new)}
    assert {tuple(c["model_gamma"]) for c in cycles if c["t_s"] < adopt["t_s"] or c["t_s"] > revert["t_s"]} \
        == {(0.25, 0.25)}
    out = _qtsd("replay", d.log)
    assert out.returncode == 0, out.stderr + out.stdout
    assert "2 operator model command(s) given to the controller again" in out.stdout
    assert "determinism check: reproduced" in out.stdout
    assert read_run(d.log).events  # the official reader reads the new event fields too


@pytest.mark.slow
def test_a_daemon_with_adaptation_off_refuses_every_model_command_naming_the_setting(daemon_factory):
    d = daemon_factory(speed=50)
    d.wait_ready()
    for action in ("status", "freeze", "resume", "adopt", "revert"):
        _refused(_qtsd("ctl", "--socket", d.socket, "model", action),
                 f'model {action} refused: model.adaptation is "off": nothing is estimated')
    assert d.stop() < 2.0
