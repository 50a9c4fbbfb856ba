"""What docs/operating.md tells the operator to type, through `qtsd run` on the simulated plant and `qtsd ctl`
as the operator types it: `qtsd ctl ack` and `ack all` take every waiting alarm off the list, an experiment
leaves the pumps in manual at its last step's flows, and `qtsd ctl mode safe` gives every pump
`safety.safe_flows_m3s`. (The rules themselves are held on the operator's part in tests/runtime/test_operator.py;
these hold the command line the page shows.)"""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from helpers.service_harness import ROOT
from qtsd.config import Config

# The drill's plant (Table II mismatch, sensor noise) with h2's loop open twice, for two rounds of alarms.
TWO_LOSSES = """duration_s = 3600.0
seed = 3
[plant]
gamma_a = 0.40
gamma_b = 0.35
initial_levels_m = [0.115, 0.10, 0.10, 0.075]
sensor_noise_std_m = 0.0005
[[event]]
kind = "sensor_open"
at_s = 8.0
channel = 2
duration_s = 8.0
[[event]]
kind = "sensor_open"
at_s = 60.0
channel = 2
duration_s = 8.0
"""


def _ctl(socket_path, *args):
    out = subprocess.run([sys.executable, "-m", "qtsd.cli", "ctl", "--socket", str(socket_path), *args],
                         capture_output=True, text=True, env=dict(os.environ, PYTHONPATH=str(ROOT)), timeout=30)
    assert out.returncode == 0 and "Traceback" not in out.stderr, (args, out.stdout, out.stderr)
    return out.stdout


def _waiting(status) -> list[str]:
    return [row["alarm"] for row in status["alarm_list"] if row["state"] != "active_acknowledged"]


@pytest.mark.slow
def test_ack_and_ack_all_take_every_waiting_alarm_off_the_list(daemon_factory, tmp_path):
    """"qtsd ctl ack sensor_failed:h2 # or `qtsd ctl ack` (or `ack all`) for every unacknowledged alarm" """
    scenario = tmp_path / "two-losses.toml"
    scenario.write_text(TWO_LOSSES)
    d = daemon_factory(scenario=scenario, speed=25)
    d.wait_ready()
    for at_s, typed in ((48, ()), (100, ("all",))):
        status = d.wait_plant_time(at_s)  # the loop was open 8 s; h2 is trusted again 12 s after it reads
        assert {"sensor_failed:h2", "blind:T2"} <= set(_waiting(status)), status["alarm_list"]
        _ctl(d.socket, "ack", *typed)
        assert _waiting(d.ctl({"cmd": "status"})) == [], typed
    assert d.stop() < 10 and d.proc.returncode == 0


@pytest.mark.slow
def test_an_experiment_leaves_the_pumps_in_manual_at_its_last_step_and_mode_safe_gives_the_safe_flows(
        daemon_factory, tmp_path):
    """"Afterwards the pumps stay in manual at the last step's flows." and
    "qtsd ctl mode safe # every pump to safety.safe_flows_m3s" """
    d = daemon_factory(speed=25)
    d.wait_ready()
    start = d.ctl({"cmd": "status"})["t_s"]
    _ctl(d.socket, "experiment", "steady-states", "--step", "6e-6", "5e-6", "8", "--step", "7e-6", "6e-6", "8")
    status = d.wait_plant_time(start + 40)  # both steps held, and a few cycles after the last
    assert status["experiment"] is None and status["mode"] == "manual"
    assert status["pump_flow_m3s"] == pytest.approx([7e-6, 6e-6], abs=1e-12)
    _ctl(d.socket, "mode", "safe")
    status = d.wait_plant_time(status["t_s"] + 12)
    assert status["mode"] == "safe" and status["output_mode"] == "safe"
    assert status["pump_flow_m3s"] == list(Config().safety.safe_flows_m3s)
    assert d.stop() < 10 and d.proc.returncode == 0


def test_the_drill_goes_as_the_page_tells_it(tmp_path, capsys):
    """"h2's loop is open for 20 s. With the 12 s of checks when it reads again, T2 is blind for 32 s [...] h2 is
    trusted again at 232 s." and "h4's frozen transmitter is found stuck at 452 s [...] until the reading moves
    and is trusted again, at 512 s." and "No trip is raised", through `qtsd sim` on the shipped drill."""
    from qtsd.cli.main import main
    from qtsd.recording.reader import read_run

    log = tmp_path / "drill.mcap"
    assert main(["sim", str(ROOT / "config" / "scenarios" / "fault-drill.toml"), "--log", str(log)]) == 0
    capsys.readouterr()
    events = read_run(log).events

    def at(kind, alarm=None):
        return [e["t_s"] for e in events if e["kind"] == kind and (alarm is None or e.get("data", {}).get("alarm") == alarm)]

    (opened,) = [e for e in events if e["kind"] == "sensor_open"]
    assert opened["data"] == {"channel": 2, "duration_s": 20.0}  # "h2's loop is open for 20 s"
    t0 = opened["t_s"]
    # blind for 32 s (the drill's later faults blind it again, later)
    assert at("alarm", "blind:T2")[0] == t0 and at("alarm_cleared", "blind:T2")[0] == t0 + 32.0
    assert at("sensor_trusted")[0] == 232.0 == t0 + 20.0 + 12.0
    (froze,) = [e for e in events if e["kind"] == "sensor_stuck"]
    assert froze["t_s"] == 400.0 and froze["data"]["channel"] == 4  # "its readings since 400 s"
    assert at("alarm", "sensor_stuck:h4")[0] == 452.0 and at("sensor_trusted")[1] == 512.0
    assert at("trip") == []
