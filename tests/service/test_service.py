"""`qtsd run` as a real subprocess on the simulated plant, checked through its control socket and its log.

The daemon runs the paper's 4 s period on a plant clock scaled up (speed), so
a 30-minute drill takes seconds of wall time through exactly the loop, the
safety layer, the socket and the recorder of a real run.
"""

from __future__ import annotations

import json
import math
import os
import socket
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from helpers import warm
from helpers.service_harness import ROOT, STOP_TIMEOUT_S, events_of, read_log

pytestmark = pytest.mark.slow  # starts processes or waits on the wall clock (tests/helpers/lanes.py)

SCENARIOS = ROOT / "config" / "scenarios"
FLOW_MAX = 13.85e-6


def _config(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "qtsd.toml"
    path.write_text(text)
    return path


def _cycles_between(log, t0, t1):
    return [c for c in log["/qtsd/cycle"] if t0 <= c["t_s"] < t1]


def _true_offset_m(log, t0, t1, setpoint):
    plant = [p for p in log["/qtsd/sim/plant"] if t0 <= p["t_s"] < t1]
    h = np.array([p["levels_m"] for p in plant])
    return float(np.abs(h[:, 1] - setpoint[0]).mean()), float(np.abs(h[:, 3] - setpoint[1]).mean())


def test_setpoint_changes_are_tracked_and_sigterm_leaves_a_clean_log_and_safe_pumps(daemon_factory):
    d = daemon_factory(scenario=SCENARIOS / "paper-table2.toml", speed=100)
    d.wait_ready()
    assert d.ctl({"cmd": "setpoint", "h2_m": 0.0935, "h4_m": 0.0675})["ok"]
    d.wait_plant_time(500)
    reply = d.ctl({"cmd": "setpoint", "h2_m": 0.110, "h4_m": 0.080})
    assert reply == {"ok": True, "setpoint_m": [0.110, 0.080]}
    moved_at = d.ctl({"cmd": "status"})["t_s"]
    d.wait_plant_time(moved_at + 700)
    took_s = d.stop()
    assert d.proc.returncode == 0, d.stderr()
    assert took_s < STOP_TIMEOUT_S
    log = read_log(d.log)  # the official reader with the summary: the file was closed cleanly
    end = log["/qtsd/cycle"][-1]["t_s"]
    # the paper's claim, on the true levels: no offset once settled (< 0.5 mm over the last 100 s)
    assert max(_true_offset_m(log, 400, 500, (0.0935, 0.0675))) < 0.5e-3
    assert max(_true_offset_m(log, end - 100, end + 1, (0.110, 0.080))) < 0.5e-3
    assert events_of(log, "stop") and "safe state" in events_of(log, "stop")[0]["detail"]
    # after the stop the true pumps deliver nothing (the safe state), seen from the plant side
    assert log["/qtsd/sim/plant"][-1]["flow_m3s"] == [0.0, 0.0]
    assert all(c["mode"] == "auto" for c in log["/qtsd/cycle"])


def test_notify_socket_gets_ready_watchdog_and_stopping(daemon_factory, tmp_path):
    notify_path = tmp_path / "notify.sock"
    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    notify.bind(str(notify_path))
    notify.settimeout(10)
    # the rotating recorder, with files that rotate (and compact) every 100 s of plant time
    config = _config(tmp_path, "[recorder]\nrotate_interval_s = 100.0\n")
    d = daemon_factory(config=config, speed=100, log_dir=tmp_path / "logs",
                       extra_env={"NOTIFY_SOCKET": str(notify_path), "WATCHDOG_USEC": "2000000"})
    messages = []
    while not any("READY=1" in m for m in messages):
        messages.append(notify.recv(4096).decode())
    ready = next(m for m in messages if "READY=1" in m)
    assert f"MAINPID={d.proc.pid}" in ready and "STATUS=" in ready
    assert d.socket.exists()  # READY comes after the start-up checks and the socket
    watchdogs = 0
    while watchdogs < 80:  # 320 s of plant time: three rotations behind us
        watchdogs += "WATCHDOG=1" in notify.recv(4096).decode()
    assert d.stop() < STOP_TIMEOUT_S and d.proc.returncode == 0
    notify.settimeout(0.5)
    rest = []
    try:
        while True:
            rest.append(notify.recv(4096).decode())
    except TimeoutError:
        pass
    assert any("STOPPING=1" in m for m in rest), rest
    notify.close()
    from qtsd.recording.reader import read_run

    (run_dir,) = (tmp_path / "logs").glob("run-*")
    run = read_run(run_dir)
    assert len(run.files) >= 4 and not run.truncated  # closed cleanly, every file with its footer
    # every cycle across the files, numbered with the deadlines a loaded machine skipped before it
    assert run.cycles[0]["cycle"] == 0
    assert all(b["cycle"] == a["cycle"] + 1 + b["skipped_deadlines"] for a, b in zip(run.cycles, run.cycles[1:]))


def test_fault_drill_alarms_safe_outputs_within_one_cycle_and_recovery(shipped_drills):
    # The session's one run of config/scenarios/fault-drill.toml under the daemon (tests/helpers/drills.py,
    # the run tests/service/test_drills_end_tracking.py reads too): `qtsd run --speed 50` (an 80 ms period),
    # the drill's setpoint given by the operator as the daemon comes up, and its 1800 s to the end (--cycles).
    # h4's transmitter freezes at 400 s: its readings since are retracted and T4 is fed for its blind-time
    # budget (T3 is measured, and raises T4 no higher than itself). Once h4 reads again (500 s) and has
    # passed its checks, it is trusted again; any blind trip gives the pumps back on its own: nobody
    # resets anything.
    drill = shipped_drills["fault-drill"]
    assert [(s.h2_m, s.h4_m) for s in drill.scenario.setpoint] == [(0.100, 0.075)]  # the setpoint below
    log = drill.finished_log()
    assert log["/qtsd/cycle"][-1]["t_s"] >= 1800 - 4.0  # the whole drill ran
    alarms = [(e["t_s"], e["detail"].split(":")[0] + ":" + e["detail"].split(":")[1]) for e in events_of(log, "alarm")]

    def raised(name, t0, t1):
        return any(t0 <= t <= t1 and a.startswith(name) for t, a in alarms)

    period = 4.0
    # a pulled cable (0 mA) is a failed sensor the next cycle, never fed to the estimator while it lasts
    assert raised("sensor_failed:h2", 200, 200 + period)
    assert all(math.isnan(c["estimator_levels_m"][1]) for c in _cycles_between(log, 200 + period, 220))
    # shorter than its blind-time budget, with the 3 cycles of checks when it reads again: the pumps fed
    # T2 all along, and no trip
    assert all(c["pump_flow_m3s"][0] > 0 and not c["trips"] for c in _cycles_between(log, 200, 400))
    assert not events_of(log, "trip_reset") and len(events_of(log, "trip_released")) == len(events_of(log, "trip"))
    # a frozen transmitter is called stuck after stuck_cycles identical readings
    assert raised("sensor_stuck:h4", 400, 400 + 16 * period)
    assert raised("blind:T4", 400, 400 + 16 * period)
    assert all(math.isnan(c["estimator_levels_m"][3]) for c in _cycles_between(log, 400 + 16 * period, 500))
    # a pump that stops delivering shows as T1 filling slower than its commanded flow allows
    assert raised("flow_mismatch:T1", 700, 700 + 3 * period)
    # the DAQ failing: the pumps get the safe state (off) from the first failed cycle on
    failing = _cycles_between(log, 1000, 1020)
    assert failing and all(c["mode"] == "safe" and c["qp_status"] == "not_run" for c in failing)
    first = failing[0]
    assert first["t_s"] < 1000 + period and first["pump_flow_m3s"] == [0.0, 0.0]
    plant_during = [p for p in log["/qtsd/sim/plant"] if 1000 + period <= p["t_s"] < 1020]
    assert all(p["flow_m3s"] == [0.0, 0.0] for p in plant_during)
    assert [e for e in events_of(log, "reconnect") if 1020 <= e["t_s"] <= 1040]
    # a 15 mm step of h1's transmitter is held back as implausible in the cycle it happens
    assert raised("sensor_implausible:h1", 1500, 1500 + period)
    # control resumes after every fault: within 1 mm again before the next one comes
    # (the first 200 s are the start-up transient)
    for t_next in (400, 1000, 1250, 1500, 1800):
        assert max(_true_offset_m(log, t_next - 100, t_next, (0.100, 0.075))) < 1.0e-3, t_next
    after = [c for c in log["/qtsd/cycle"] if c["t_s"] > 1100]
    assert all(c["mode"] == "auto" for c in after)
    # a leak is what offset-free control exists for: the disturbance estimate of T2 takes it up
    d_before = np.mean([c["disturbance_m"][1] for c in _cycles_between(log, 1150, 1250)])
    d_after = np.mean([c["disturbance_m"][1] for c in _cycles_between(log, 1400, 1500)])
    assert d_after < d_before


def test_manual_flows_that_would_overflow_trip_and_the_trip_latches_until_reset(daemon_factory, tmp_path):
    d = daemon_factory(scenario=SCENARIOS / "paper-table2.toml", speed=100)
    d.wait_ready()
    reply = d.ctl({"cmd": "mode", "mode": "manual", "flows_m3s": [FLOW_MAX, FLOW_MAX]})
    assert reply["ok"] and "trip" in reply["warning"]
    deadline = time.monotonic() + 30
    while not d.ctl({"cmd": "status"})["trips"]:
        assert time.monotonic() < deadline, "no trip"
        time.sleep(0.05)
    status = d.ctl({"cmd": "status"})
    tank = status["trips"][0].split(":")[1]
    i = int(tank[1]) - 1
    refused = d.ctl({"cmd": "reset", "tank": tank})
    assert not refused["ok"] and "resets only below" in refused["error"]
    assert d.ctl({"cmd": "mode", "mode": "auto"})["ok"]
    # the trip holds its pumps off in auto too, until the level is back down and an operator resets it
    t_trip = status["t_s"]
    d.wait_plant_time(t_trip + 120)
    while not d.ctl({"cmd": "reset"})["ok"]:
        assert time.monotonic() < deadline + 60
        time.sleep(0.1)
    t_reset = d.ctl({"cmd": "status"})["t_s"]
    d.wait_plant_time(t_reset + 40)
    d.stop()
    log = read_log(d.log)
    # the piping: pump A fills T1 (which drains into T2) and T4; pump B fills T3 (into T4) and T2
    feeders = {"T1": [0], "T2": [0, 1], "T3": [1], "T4": [0, 1]}[tank]
    trip = events_of(log, "trip")[0]
    assert trip["detail"].startswith(tank) and ", ".join("AB"[j] for j in feeders) in trip["detail"]
    # the cycle that saw the tank at the trip level already stopped the pumps that feed it
    at_trip = [c for c in log["/qtsd/cycle"] if f"high_high:{tank}" in c["trips"]]
    assert at_trip[0]["levels_m"][i] >= 0.195
    assert all(c["pump_flow_m3s"][j] == 0.0 for c in at_trip for j in feeders)
    true_max = max(max(p["levels_m"]) for p in log["/qtsd/sim/plant"])
    assert true_max < 0.20  # no tank overflowed
    assert events_of(log, "trip_reset")
    resumed = [c for c in log["/qtsd/cycle"] if c["t_s"] > t_reset + 8]
    assert resumed and all(c["pump_flow_m3s"][0] > 0 for c in resumed)
    commands = [e["detail"] for e in events_of(log, "command")]
    assert any(c.startswith("mode") and "manual" in c for c in commands) and any(c.startswith("reset") for c in commands)


def test_malformed_and_stalled_clients_change_nothing(daemon_factory):
    d = daemon_factory(speed=50)
    before = d.wait_ready()
    stalled = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    stalled.connect(str(d.socket))
    stalled.sendall(b'{"cmd": "setpoint", "h2_m": 0.1')  # half a request, then silence
    silent = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    silent.connect(str(d.socket))
    bad = [
        b"not json\n",
        b"[1, 2]\n",
        b'{"cmd": "launch"}\n',
        b'{"cmd": "setpoint", "h2_m": "high", "h4_m": 0.07}\n',
        b'{"cmd": "setpoint", "h2_m": 0.3, "h4_m": 0.07}\n',
        b'{"cmd": "setpoint", "h2_m": 0.1, "h4_m": 0.07, "force": true}\n',
        b'{"cmd": "mode", "mode": "manual", "flows_m3s": [1.0, 0]}\n',
        b'{"cmd": "mode", "mode": "turbo"}\n',
        b'{"cmd": "reset", "tank": "T9"}\n',
        b'{"cmd": "experiment", "name": "x", "steps": []}\n',
        b"\xff\xfe\n",
    ]
    replies = []
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as c:
        c.connect(str(d.socket))
        c.settimeout(5)
        f = c.makefile("rb")
        for line in bad:
            c.sendall(line)
            replies.append(json.loads(f.readline()))
        c.sendall(b"x" * 10000 + b"\n")  # oversized: an error, then the daemon hangs up
        replies.append(json.loads(f.readline()))
    assert all(r["ok"] is False and r["error"] for r in replies), replies
    assert "unknown cmd 'launch'" in replies[2]["error"]
    assert "outside the level limits" in replies[4]["error"]
    assert "force" in replies[5]["error"]
    assert "longer than" in replies[-1]["error"]
    time.sleep(1.0)
    after = d.ctl({"cmd": "status"})
    assert after["setpoint_m"] == before["setpoint_m"] and after["mode"] == "auto"
    assert after["cycle"] > before["cycle"] + 5  # cycles went on while clients stalled
    d.stop()
    stalled.close()
    silent.close()
    log = read_log(d.log)
    errors = [c["start_error_s"] for c in log["/qtsd/cycle"]]
    assert max(errors) < 0.04 and not any(c["overrun"] for c in log["/qtsd/cycle"])  # well inside the 80 ms period
    assert not events_of(log, "command")  # nothing was accepted


def test_start_up_refuses_a_failed_sensor_with_one_clear_message(tmp_path):
    scenario = tmp_path / "open.toml"
    scenario.write_text('[[event]]\nkind = "sensor_open"\nat_s = 0.0\nchannel = 3\nduration_s = 100.0\n')
    out = warm.run([sys.executable, "-m", "qtsd.cli", "run", "--scenario", str(scenario), "--socket",
                          str(tmp_path / "s.sock"), "--cycles", "3"], capture_output=True, text=True,
                         env=dict(os.environ, PYTHONPATH=str(ROOT)), timeout=60)
    assert out.returncode == 2
    assert "h3 0.00 mA (failed)" in out.stderr and "Traceback" not in out.stderr
    assert len(out.stderr.strip().splitlines()) == 1


def test_identification_experiment_steps_the_pumps_in_manual_and_marks_the_log(daemon_factory):
    d = daemon_factory(scenario=SCENARIOS / "paper-table2.toml", speed=100)
    d.wait_ready()
    steps = [{"flows_m3s": [6e-6, 5e-6], "hold_s": 60.0}, {"flows_m3s": [0.0, 0.0], "hold_s": 40.0}]
    reply = d.ctl({"cmd": "experiment", "name": "drain-test", "steps": steps})
    assert reply == {"ok": True, "experiment": "drain-test", "steps": 2, "duration_s": 100.0}
    started = d.ctl({"cmd": "status"})["t_s"]
    d.wait_plant_time(started + 130)
    d.stop()
    log = read_log(d.log)
    step_events = events_of(log, "experiment_step")
    assert [e["data"]["flows_m3s"] for e in step_events] == [[6e-6, 5e-6], [0.0, 0.0]]
    end = events_of(log, "experiment_end")
    assert end and end[0]["data"]["why"] == "complete"
    t1, t2 = step_events[0]["t_s"], step_events[1]["t_s"]
    assert 60 - 1 <= t2 - t1 <= 64 + 1  # held for its hold_s, to the next 4 s cycle (plus start jitter)
    first = _cycles_between(log, t1, t2)
    second = _cycles_between(log, t2, end[0]["t_s"])
    assert all(c["mode"] == "manual" and c["pump_flow_m3s"] == pytest.approx([6e-6, 5e-6], abs=1e-12) for c in first)
    assert all(c["pump_flow_m3s"] == [0.0, 0.0] for c in second)
    # the true plant got exactly that (pumps off: no flow at all)
    plant = [p for p in log["/qtsd/sim/plant"] if t2 + 1 <= p["t_s"] < end[0]["t_s"]]
    assert plant and all(p["flow_m3s"] == [0.0, 0.0] for p in plant)


def _ctl(*args, socket_path):
    return warm.run([sys.executable, "-m", "qtsd.cli", "ctl", "--socket", str(socket_path), *args],
                          capture_output=True, text=True, env=dict(os.environ, PYTHONPATH=str(ROOT)), timeout=30)


def test_qtsd_ctl_speaks_for_the_operator_and_the_socket_has_the_configured_permissions(daemon_factory, tmp_path):
    config = _config(tmp_path, '[service]\nsocket_mode = "0600"\n')
    d = daemon_factory(config=config, speed=50)
    d.wait_ready()
    assert oct(d.socket.stat().st_mode & 0o777) == "0o600"
    out = _ctl("status", socket_path=d.socket)
    assert out.returncode == 0 and "mode auto" in out.stdout
    # no alarm, but a loaded machine's cycle_overrun, which waits for an ack after it clears (ISA-18.2)
    listed = out.stdout.split("  alarms         ", 1)[1].splitlines()
    assert listed[0] == "none" or all("cycle_overrun" in line for line in listed[1:]), out.stdout
    out = _ctl("setpoint", "0.25", "0.08", socket_path=d.socket)
    assert out.returncode == 2 and "outside the level limits" in out.stderr and "Traceback" not in out.stderr
    out = _ctl("mode", "manual", "--flows", "1e-5", "0", socket_path=d.socket)
    assert out.returncode == 0 and "manual" in out.stdout
    assert d.ctl({"cmd": "status"})["mode"] == "manual"
    d.stop()
    out = _ctl("status", socket_path=d.socket)
    assert out.returncode == 2 and ("qtsd is not running" in out.stderr or "no control socket" in out.stderr)


def test_a_sigkilled_daemon_leaves_every_cycle_but_the_last_and_its_log_replays(daemon_factory, tmp_path):
    from qtsd.recording.reader import read_run
    from qtsd.tools.replay import replay

    logs = tmp_path / "logs"
    d = daemon_factory(scenario=SCENARIOS / "fault-drill.toml", speed=100, log_dir=logs)
    d.wait_ready()
    d.wait_plant_time(260)  # past the open h2 sensor: coasting and NaN channels are in the log
    completed = d.ctl({"cmd": "status"})["cycle"]
    d.proc.kill()
    d.proc.wait()
    (run_dir,) = logs.glob("run-*")
    run = read_run(run_dir)
    assert run.truncated  # no footer: the writer was killed
    numbers = [c["cycle"] for c in run.cycles]
    # in order, none missing: a loaded machine may skip deadlines, and the next record counts them
    assert numbers[0] == 0 and all(b["cycle"] == a["cycle"] + 1 + b["skipped_deadlines"]
                                   for a, b in zip(run.cycles, run.cycles[1:]))
    assert numbers[-1] >= completed - 1  # at most the cycle in progress is lost (status said `completed` ran)
    report = replay(run)
    assert report.reproduced and report.compared >= len(numbers) - 1, report


def test_speed_on_a_hardware_driver_is_refused_without_the_hil_flag(tmp_path):
    out = warm.run([sys.executable, "-m", "qtsd.cli", "run", str(ROOT / "config" / "lab-adam.toml"),
                          "--speed", "10", "--socket", str(tmp_path / "s.sock")], capture_output=True, text=True,
                         env=dict(os.environ, PYTHONPATH=str(ROOT)), timeout=60)
    assert out.returncode == 2 and "--hil-dry-run" in out.stderr and "Traceback" not in out.stderr


def test_mode_transfers_are_bumpless(daemon_factory, tmp_path):
    config = _config(tmp_path, "[service]\ninitial_setpoint_m = [0.0935, 0.0675]\n")
    d = daemon_factory(config=config, scenario=SCENARIOS / "paper-table2.toml", speed=100)
    d.wait_ready()
    d.wait_plant_time(500)
    held = d.ctl({"cmd": "mode", "mode": "manual"})  # no flows: hold what the pumps get now
    t_manual = d.ctl({"cmd": "status"})["t_s"]
    d.wait_plant_time(t_manual + 40)
    away = [held["flows_m3s"][0] + 1.5e-6, held["flows_m3s"][1] - 1.0e-6]  # the operator moves the pumps
    assert d.ctl({"cmd": "mode", "mode": "manual", "flows_m3s": away})["ok"]
    d.wait_plant_time(t_manual + 140)
    assert d.ctl({"cmd": "mode", "mode": "auto"})["ok"]
    t_auto = d.ctl({"cmd": "status"})["t_s"]
    d.wait_plant_time(t_auto + 100)
    d.stop()
    cycles = read_log(d.log)["/qtsd/cycle"]
    first_manual = next(i for i, c in enumerate(cycles) if c["mode"] == "manual")
    last_manual = max(i for i, c in enumerate(cycles) if c["mode"] == "manual")
    last_auto, back = cycles[first_manual - 1], cycles[last_manual + 1:]
    # auto -> manual: the pumps keep exactly the flows they had
    # (the log keeps flows to 1e-12 m^3/s, docs/log.md; the reply has every digit)
    assert held["flows_m3s"] == pytest.approx(last_auto["pump_flow_m3s"], abs=5e-13)
    assert cycles[first_manual]["pump_flow_m3s"] == last_auto["pump_flow_m3s"]  # to the log's last digit
    # manual -> auto: what makes the transfer bumpless is that the controller takes over from where
    # the plant is. It was told every cycle the flows the pumps really had (its move penalty starts
    # from the manual flows, not from its own command before manual), and its estimate followed the
    # levels all through manual, so it does not act on a stale picture of the plant.
    manual_flows = cycles[last_manual]["pump_flow_m3s"]
    assert back[0]["mode"] == "auto" and back[0]["previous_flows_m3s"] == manual_flows
    for c in cycles[first_manual:last_manual + 2]:
        assert np.abs(np.subtract(c["estimate_m"], c["levels_m"])).max() < 2e-3  # 4 x the 0.5 mm noise


def test_a_client_that_floods_requests_and_never_reads_cannot_delay_a_cycle(daemon_factory):
    d = daemon_factory(speed=50)  # an 80 ms period
    d.wait_ready()
    flood = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    flood.connect(str(d.socket))
    flood.setblocking(False)
    burst = b'{"cmd": "status"}\n' * 4000
    sent, dropped = 0, False
    until = time.monotonic() + 3.0
    while time.monotonic() < until:  # keep sending; never read a reply
        try:
            sent += flood.send(burst)
        except BlockingIOError:
            time.sleep(0.001)
        except (BrokenPipeError, ConnectionResetError):
            dropped = True
            break
    status = d.ctl({"cmd": "status"})  # another operator still gets an answer
    assert status["ok"] and status["mode"] == "auto"
    d.stop()
    flood.close()
    assert dropped or sent > 1_000_000
    cycles = read_log(d.log)["/qtsd/cycle"]
    assert not any(c["overrun"] for c in cycles)
    assert max(c["start_error_s"] for c in cycles) < 0.03, max(c["start_error_s"] for c in cycles)
    assert not any(a.startswith("sensor_implausible") for c in cycles for a in c["alarms"])


def test_run_with_a_scenario_logs_its_events_as_the_dry_run_does(daemon_factory, tmp_path):
    # docs/scenarios.md: a scenario's events reach /qtsd/event; before, `qtsd sim` and `qtsd rehearse`
    # logged them and `qtsd run --scenario` did not (the daemon had its own loop).
    scenario = tmp_path / "events.toml"
    scenario.write_text('[[event]]\nkind = "sensor_bias"\nat_s = 20.0\nchannel = 2\nbias_m = 0.002\n\n'
                        '[[event]]\nkind = "leak"\nat_s = 40.0\ntank = 1\narea_m2 = 1e-6\n')
    d = daemon_factory(scenario=scenario, speed=100)
    d.wait_ready()
    d.wait_plant_time(60)
    d.stop()
    log = read_log(d.log)
    (bias,) = events_of(log, "sensor_bias")
    (leak,) = events_of(log, "leak")
    assert bias["t_s"] == 20.0 and bias["data"] == {"channel": 2, "bias_m": 0.002}
    assert leak["t_s"] == 40.0 and leak["data"]["tank"] == 1
