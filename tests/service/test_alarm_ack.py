"""The weekend case of docs/operating.md, through `qtsd run` on the simulated plant and `qtsd ctl` as the operator types it.

As the fault drill's first fault (config/scenarios/fault-drill.toml), h2's loop opens for 20 s (at 40 s
here, and nothing else happens), with nobody at the console. Afterwards the plant tracks again and the alarm's cause has cleared, but nobody
has acknowledged it: `qtsd ctl status` still lists it, first, as cleared and unacknowledged
(ANSI/ISA-18.2-2016's state D, "returned to normal, unacknowledged"). `qtsd ctl ack` returns it to
normal (state A). The log holds every change and the operator's command, and still replays exactly.
"""

from __future__ import annotations

import os
import sys

import pytest

from helpers import warm
from helpers.service_harness import ROOT, read_log, events_of
from qtsd.safety.alarms import states_from_record

KEY = "sensor_failed:h2"
# The drill's plant (Table II mismatch, sensor noise) and its first fault alone.
SHORT_FAULT = """duration_s = 3600.0
seed = 7
[plant]
gamma_a = 0.40
gamma_b = 0.35
initial_levels_m = [0.115, 0.10, 0.10, 0.075]
sensor_noise_std_m = 0.0005
[[event]]
kind = "sensor_open"
at_s = 40.0
channel = 2
duration_s = 20.0
"""


def _ctl(socket_path, *args):
    return warm.run([sys.executable, "-m", "qtsd.cli", "ctl", "--socket", str(socket_path), *args],
                          capture_output=True, text=True, env=dict(os.environ, PYTHONPATH=str(ROOT)), timeout=30)


@pytest.mark.slow
def test_an_alarm_that_cleared_unseen_waits_in_the_status_until_qtsd_ctl_ack(daemon_factory, tmp_path):
    from qtsd.recording.reader import read_run
    from qtsd.tools.replay import replay

    scenario = tmp_path / "short-fault.toml"
    scenario.write_text(SHORT_FAULT)
    d = daemon_factory(scenario=scenario, speed=25)
    d.wait_ready()
    d.wait_plant_time(200)  # the loop was open 40-60 s; by now h2 reads again and the plant tracks
    status = d.ctl({"cmd": "status"})
    h, r = status["levels_m"], status["setpoint_m"]
    assert abs(h[1] - r[0]) < 0.003 and abs(h[3] - r[1]) < 0.003, status  # tracking (0.5 mm of noise)
    out = _ctl(d.socket, "status")
    assert out.returncode == 0, out.stderr
    lines = out.stdout.splitlines()
    assert "mode auto" in lines[0] and "  trips          none" in lines
    alarms = lines[next(i for i, line in enumerate(lines) if line.startswith("  alarms")) + 1:]
    rows = [line.strip() for line in alarms if line.startswith("    ")]
    mine = next(i for i, r in enumerate(rows) if KEY in r)
    assert rows[mine].startswith(f"CLEARED, UNACKNOWLEDGED  {KEY} (raised t = 40 s, cleared t = 60 s)")
    assert "NE43" in rows[mine]  # why it was raised
    assert not any(r.startswith("active, acknowledged") for r in rows[:mine])  # what waits for someone comes first
    assert KEY not in d.ctl({"cmd": "status"})["alarms"]  # its cause has cleared
    assert next(line for line in lines if line.startswith("  why")).split()[1].startswith("auto")

    out = _ctl(d.socket, "ack", "no_such:alarm")
    assert out.returncode != 0 and "'no_such:alarm' is not an alarm on the list" in out.stderr
    assert "Traceback" not in out.stderr and len(out.stderr.strip().splitlines()) == 1
    out = _ctl(d.socket, "ack", KEY)
    assert out.returncode == 0 and out.stdout.strip() == f"acknowledged: {KEY}"
    out = _ctl(d.socket, "status")
    assert KEY not in out.stdout
    status = d.ctl({"cmd": "status"})
    assert status["mode"] == "auto" and status["trips"] == []
    acked_at = status["t_s"]
    d.wait_plant_time(acked_at + 20)
    # a pump held at its flow limit is marked, and the status says why the pumps run so
    assert _ctl(d.socket, "mode", "manual", "--flows", "13.85e-6", "5e-6").returncode == 0
    d.wait_plant_time(d.ctl({"cmd": "status"})["t_s"] + 8)
    out = _ctl(d.socket, "status").stdout
    assert "  pumps [ml/s]   A 13.85 (at max flow limit)  B 5.00" in out.splitlines()
    assert "  why            manual; pump A at its upper flow limit" in out.splitlines()
    assert d.stop() < 2.0

    log = read_log(d.log)
    changes = [(e["kind"], e["data"]["alarm_state"]) for e in log["/qtsd/event"]
               if e["kind"].startswith("alarm") and (e.get("data") or {}).get("alarm") == KEY]
    assert changes == [("alarm", "active_unacknowledged"), ("alarm_cleared", "cleared_unacknowledged"),
                       ("alarm_acknowledged", "normal")]
    (ack,) = [e for e in events_of(log, "command") if e["data"]["command"] == "ack"]
    assert ack["data"] == {"command": "ack", "alarm": KEY}
    # the states can be had back from the cycle records alone
    cycles = log["/qtsd/cycle"]
    states = [(c["t_s"], (states_from_record(c) or {}).get(KEY, "normal")) for c in cycles]
    assert {s for t, s in states if 40 <= t < 60} == {"active_unacknowledged"}
    assert {s for t, s in states if 60 <= t < ack["t_s"] - 4} == {"cleared_unacknowledged"}
    assert {s for t, s in states if t > ack["t_s"] + 4} == {"normal"}
    (stop,) = events_of(log, "stop")
    assert stop["data"] == {"mode": "safe", "flows_m3s": [0.0, 0.0]}  # what the stop wrote (the page shows it)
    report = replay(read_run(d.log))
    assert report.reproduced and report.compared >= len(cycles) - 1, report
