"""`qtsd live` against a running daemon (the fault drill on the simulated plant): Foxglove, Prometheus,
control, bad input, and the page in a real browser.

Outside rules tested against:
- Foxglove WebSocket protocol, github:foxglove/ws-protocol docs/spec.md: subprotocol
  ``foxglove.websocket.v1``. The foxglove-sdk server (0.30) speaks it under the name ``foxglove.sdk.v1``
  only: the same messages renamed (Foxglove's stance, github discussion foxglove/1131, quoted in
  lichtblick-suite/lichtblick PR #819, which added the name to Lichtblick; foxglove/ros-foxglove-bridge
  issue #382). A client that offers only the old name is refused at the handshake (HTTP 400). The
  spec's messages: the server sends Server Info first, then Advertise (channels with id, topic,
  encoding, schemaName, schema, schemaEncoding); the client sends Subscribe
  ``{"op": "subscribe", "subscriptions": [{"id", "channelId"}]}``; Message Data is binary: opcode 0x01,
  uint32 subscription id, uint64 timestamp (ns), payload, little-endian.
- Prometheus text format: parsed with prometheus_client.parser.text_string_to_metric_families.
- HTTP status codes (RFC 9110 section 15): 400, 403, 404, 405, 409, 413; 401 for a wrong token (RFC 6750
  section 3).
"""

from __future__ import annotations

import json
import os
import socket
import struct
import time
from pathlib import Path

import jsonschema
import pytest

from helpers.live_harness import DRILL, LiveProcess, start_browser as _start_browser, write_token
from qtsd.live.guard import BACKOFF_FIRST_S
from helpers.service_harness import DaemonProcess
from qtsd.recording.logfile import walk
from qtsd.recording.reader import read_run

ROOT = Path(__file__).resolve().parents[2]
MAX_CLIENTS = 4


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("live-session")
    token = write_token(tmp / "token")
    daemon = DaemonProcess(tmp, scenario=str(DRILL), speed=25.0, log_dir=tmp / "logs")
    live = None
    try:
        daemon.wait_ready(60)
        live = LiveProcess(tmp, "--log-dir", str(tmp / "logs"), "--allow-control", "--token-file", str(tmp / "token"),
                           "--socket", str(daemon.socket), "--max-clients", str(MAX_CLIENTS))
        live.wait_for(lambda s: s["last"], 60, "a first cycle")
        yield daemon, live, token
    finally:
        if live is not None:
            live.stop()
        daemon.kill()


# -- the page, in Debian's chromium ------------------------------------------------------------------------
@pytest.fixture(scope="module")
def browser():
    b = _start_browser()
    yield b
    b.quit()


def _text(browser, element_id: str) -> str:
    """The element's text, read in one go in the page: the mimic is redrawn every cycle, and an element
    found first and read after would be gone (a stale reference)."""
    return browser.execute_script(f'const e = document.getElementById("{element_id}"); return e ? e.textContent : ""')


@pytest.mark.slow
def test_the_page_in_a_browser_shows_the_levels_moving_an_alarm_and_sends_a_setpoint(session, browser, tmp_path):
    """The live page's screenshot (docs/live-page.png, on docs/live.md) is this test's: QTSD_LIVE_SCREENSHOT=docs/live-page.png."""
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    daemon, live, token = session
    browser.get(live.http + "/")
    wait = WebDriverWait(browser, 40, poll_frequency=0.2)
    wait.until(lambda b: _text(b, "banner").startswith("live"))
    assert browser.find_element(By.ID, "window").get_attribute("value") == "900"  # 15 min by default
    assert _text(browser, "mode") == "auto" and "start error" in _text(browser, "timing")
    assert _text(browser, "solver").split(",")[0] in ("PIQP_SOLVED", "ACTIVE_SET", "UNCONSTRAINED")
    assert "start" in _text(browser, "events")  # the run's start event
    first, alarms = _text(browser, "time"), _text(browser, "alarms")
    level = _text(browser, "level-T2")
    assert "mm" in level and "--" not in level
    wait.until(lambda b: _text(b, "time") != first)  # it updates by itself
    wait.until(lambda b: _text(b, "level-T2") != level)  # the levels move
    # the drill's faults (the first at 200 s, the next at 400 s): an alarm appears
    wait.until(lambda b: _text(b, "alarms") not in ("", "none", alarms))
    shot = Path(os.environ.get("QTSD_LIVE_SCREENSHOT") or tmp_path / "live-page.png")
    browser.save_screenshot(str(shot))
    assert shot.stat().st_size > 10_000
    assert browser.execute_script('return document.getElementById("trend-levels-h2").getAttribute("points")').count(",") > 3
    # the control form sends through the daemon's socket; a wrong token is refused
    browser.find_element(By.ID, "token").send_keys("not-the-token-at-all")
    browser.find_element(By.ID, "sp-h2").send_keys("101")
    browser.find_element(By.ID, "sp-h4").send_keys("77")
    browser.find_element(By.ID, "sp-send").click()
    wait.until(lambda b: _text(b, "control-reply").startswith("refused (401)"))
    assert daemon.ctl({"cmd": "status"})["setpoint_m"] != [0.101, 0.077]
    browser.find_element(By.ID, "token").clear()
    browser.find_element(By.ID, "token").send_keys(token)
    browser.find_element(By.ID, "sp-send").click()
    wait.until(lambda b: _text(b, "control-reply").startswith(("accepted", "refused (429)")))
    if _text(browser, "control-reply").startswith("refused (429)"):
        # sent again within the wrong token's back-off (qtsd.live.guard): the operator waits it out, as told
        time.sleep(BACKOFF_FIRST_S)
        browser.find_element(By.ID, "sp-send").click()
    wait.until(lambda b: _text(b, "control-reply") == "accepted: setpoint")
    assert daemon.ctl({"cmd": "status"})["setpoint_m"] == [0.101, 0.077]
    wait.until(lambda b: "r 101.0" in _text(b, "mimic"))  # the new setpoint is drawn


# -- Foxglove live ------------------------------------------------------------------------------------
@pytest.mark.slow
def test_a_foxglove_client_gets_the_logs_channels_and_cycles_that_validate_against_the_advertised_schema(session):
    from websockets.sync.client import connect

    daemon, live, _ = session
    from websockets.exceptions import InvalidStatus

    with pytest.raises(InvalidStatus) as refused:  # an old client, e.g. Lichtblick before PR #819
        connect(live.ws, subprotocols=["foxglove.websocket.v1"], open_timeout=20)
    assert refused.value.response.status_code == 400
    # what Foxglove and Lichtblick (since PR #819) offer: both names
    with connect(live.ws, subprotocols=["foxglove.websocket.v1", "foxglove.sdk.v1"], open_timeout=20) as ws:
        assert ws.subprotocol == "foxglove.sdk.v1"
        first = json.loads(ws.recv(timeout=10))
        assert first["op"] == "serverInfo"  # "always sent to new clients upon connection"
        channels = {}
        while "/qtsd/cycle" not in channels or "/qtsd/event" not in channels:
            msg = json.loads(ws.recv(timeout=10))
            if msg["op"] == "advertise":
                channels.update({c["topic"]: c for c in msg["channels"]})
        cycle = channels["/qtsd/cycle"]
        # the same schemas and topics as the log: compare with the Schema and Channel records of its file
        walked = walk(sorted(Path(daemon.socket).parent.glob("logs/run-*/qtsd-*.mcap"))[-1])
        logged = {topic: (walked.schemas[sid], encoding) for topic, encoding, sid, _ in walked.channels.values()}
        for topic in ("/qtsd/cycle", "/qtsd/event", "/qtsd/sim/plant"):
            (name, schema_encoding, data), encoding = logged[topic]
            c = channels[topic]
            assert (c["encoding"], c["schemaName"], c["schemaEncoding"]) == (encoding, name, schema_encoding)
            assert json.loads(c["schema"]) == json.loads(data)
        schema = json.loads(cycle["schema"])
        ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 7, "channelId": cycle["id"]}]}))
        got = []
        deadline = time.monotonic() + 30
        while len(got) < 5 and time.monotonic() < deadline:
            frame = ws.recv(timeout=10)
            if isinstance(frame, bytes):
                assert frame[0] == 0x01  # Message Data
                subscription, stamp_ns = struct.unpack_from("<IQ", frame, 1)
                assert subscription == 7
                message = json.loads(frame[13:])
                jsonschema.validate(message, schema)
                got.append((stamp_ns, message))
    assert len(got) == 5
    cycles = [m["cycle"] for _, m in got]
    assert cycles == sorted(cycles) and len(set(cycles)) == 5  # live, in order
    assert all(abs(stamp / 1e9 - time.time()) < 3600 * 24 * 365 for stamp, _ in got)  # log time: real dates
    assert all(isinstance(m["levels_m"].get("h2"), float) or m["sensor_status"][1] != "ok" for _, m in got)


# -- Prometheus -------------------------------------------------------------------------------------
def _families(text: str) -> dict:
    from prometheus_client.parser import text_string_to_metric_families

    return {f.name: f for f in text_string_to_metric_families(text)}


def _samples(families: dict, name: str, label: str | None = None) -> dict:
    family = families[name]
    return {(s.labels.get(label) if label else None): s.value for s in family.samples}


@pytest.mark.slow
def test_metrics_parse_with_prometheus_own_parser_and_carry_the_cycle_the_log_holds(session):
    daemon, live, _ = session
    live.wait_for(lambda s: s["last"]["t_s"] > 240, 60, "plant time past the first fault")
    status, body, headers = live.get("/metrics")
    assert status == 200 and headers["Content-Type"].startswith("text/plain")
    families = _families(body.decode())
    t_s = _samples(families, "qtsd_run_time_seconds")[None]
    run = read_run(sorted((Path(daemon.socket).parent / "logs").glob("run-*"))[-1])
    cycle = next(c for c in run.cycles if c["t_s"] == t_s)
    levels = _samples(families, "qtsd_level_meters", "tank")
    assert levels == {f"T{i + 1}": h for i, h in enumerate(cycle["levels_m"]) if h == h}  # unknown: no sample
    assert _samples(families, "qtsd_estimate_meters", "tank") == {f"T{i + 1}": h for i, h in
                                                                  enumerate(cycle["estimate_m"])}
    assert _samples(families, "qtsd_setpoint_meters", "tank") == dict(zip(("T2", "T4"), cycle["setpoint_m"]))
    assert _samples(families, "qtsd_pump_flow_cubic_meters_per_second", "pump") == \
        {p: q for p, q in zip("AB", cycle["pump_flow_m3s"]) if q == q}
    modes = _samples(families, "qtsd_mode", "mode")
    assert modes[cycle["mode"]] == 1 and sum(modes.values()) == 1
    alarms = _samples(families, "qtsd_alarm", "alarm")
    assert {a for a, v in alarms.items() if v == 1} == set(cycle["alarms"])
    assert "sensor_failed:h2" in alarms  # the open h2 loop at 200 s, raised and since cleared
    waiting = _samples(families, "qtsd_alarm_unacknowledged", "alarm")
    assert {a for a, v in waiting.items() if v == 1} == set(cycle["unacknowledged"])
    assert alarms["sensor_failed:h2"] == 0 and waiting["sensor_failed:h2"] == 1  # cleared, nobody has acked it
    assert _samples(families, "qtsd_cycle_start_error_seconds")[None] == cycle["start_error_s"]
    assert _samples(families, "qtsd_cycle_duration_seconds")[None] == cycle["cycle_s"]
    solved = _samples(families, "qtsd_solver_status_cycles", "status")  # the parser strips _total
    assert sum(solved.values()) == _samples(families, "qtsd_cycles")[None] > 0
    assert set(solved) <= {"PIQP_SOLVED", "UNCONSTRAINED", "not_run"} | {c["qp_status"] for c in run.cycles}
    assert 0 <= _samples(families, "qtsd_last_cycle_age_seconds")[None] < 5.0


# -- control --------------------------------------------------------------------------------------------
def _post(live, message, token):
    body = json.dumps(message).encode()
    return live.post("/api/control", body, {"Content-Type": "application/json", "Authorization": f"Bearer {token}"})


@pytest.mark.slow
def test_control_reaches_the_daemon_a_refusal_carries_its_reason_and_a_wrong_token_changes_nothing(session):
    daemon, live, token = session
    code, reply = _post(live, {"cmd": "setpoint", "h2_m": 0.105, "h4_m": 0.078}, token)
    assert (code, reply) == (200, {"ok": True, "setpoint_m": [0.105, 0.078]})
    assert daemon.ctl({"cmd": "status"})["setpoint_m"] == [0.105, 0.078]
    code, reply = _post(live, {"cmd": "setpoint", "h2_m": 0.5, "h4_m": 0.078}, token)
    direct = daemon.ctl({"cmd": "setpoint", "h2_m": 0.5, "h4_m": 0.078})  # what qtsd ctl is told
    assert code == 409 and reply == direct and "outside the level limits" in reply["error"]
    code, reply = _post(live, {"cmd": "setpoint", "h2_m": 0.09, "h4_m": 0.07}, token[:-1] + "x")
    assert code == 401 and "wrong token" in reply["error"]
    code, reply = _post(live, {"cmd": "setpoint", "h2_m": 0.09, "h4_m": 0.07}, "")
    assert code in (400, 429)  # "Bearer " with nothing after it; or still backed off after the wrong one
    assert daemon.ctl({"cmd": "status"})["setpoint_m"] == [0.105, 0.078]
    time.sleep(0.6)  # the back-off after one wrong token (qtsd.live.guard.BACKOFF_FIRST_S)
    code, reply = _post(live, {"cmd": "experiment", "name": "x", "steps": []}, token)
    assert code == 400 and "setpoint, mode, reset, ack" in reply["error"]


# -- bad input -------------------------------------------------------------------------------------------
def _raw(live, data: bytes) -> bytes:
    host, port = live.http.removeprefix("http://").rsplit(":", 1)
    with socket.create_connection((host, int(port)), timeout=10) as s:
        s.sendall(data)
        out = b""
        while chunk := s.recv(65536):
            out += chunk
    return out


@pytest.mark.slow
def test_bad_requests_get_clear_http_errors_and_extra_clients_a_503(session):
    _, live, token = session
    code, body, _ = live.get("/etc/passwd")
    assert code == 404 and json.loads(body)["error"].startswith("no such page")
    assert _raw(live, b"GARBAGE\r\n\r\n").startswith(b"HTTP/1.0 400")
    assert _raw(live, b"GET / HTTP/1.1\r\n" + b"X: y\r\n" * 200 + b"\r\n").split(b" ")[1] in (b"431", b"400")
    code, reply = live.post("/metrics", b"{}", {"Content-Type": "application/json"})
    assert code == 405
    headers = {"Content-Type": "application/json", "Authorization": f"Bearer {token}"}
    code, reply = live.post("/api/control", b"{not json", headers)
    assert code == 400 and "not JSON" in reply["error"]
    code, reply = live.post("/api/control", b"x" * 5000, headers)
    assert code == 413
    # connections held open, saying nothing, take no thread and no slot: served beside them, closed after 5 s
    held = [socket.create_connection(live.http.removeprefix("http://").rsplit(":", 1), timeout=10)
            for _ in range(2 * MAX_CLIENTS)]
    try:
        time.sleep(0.5)
        assert _raw(live, b"GET /api/state HTTP/1.0\r\n\r\n").startswith(b"HTTP/1.0 200")
        time.sleep(5.0)
        assert all(s.recv(1) == b"" for s in held)  # closed without a word: they never sent a request
    finally:
        for s in held:
            s.close()




def _alarm_rows(browser) -> list[dict]:
    """The page's alarm list as the operator reads it: each item's class (its state) and text, and its ack button."""
    return browser.execute_script(
        'return Array.from(document.querySelectorAll("#alarms li")).map((li) => ({state: li.className, '
        'text: li.textContent, ack: li.querySelector("button[data-ack]") ? li.querySelector("button").dataset.ack : null}))')


@pytest.mark.slow
def test_the_page_keeps_an_alarm_whose_cause_cleared_until_its_ack_button_is_pressed(session, browser):
    # The drill's first fault: h2's loop open 200-220 s (8 s of wall time at speed 25), long before anyone acks.
    from selenium.webdriver.common.by import By
    from selenium.webdriver.support.ui import WebDriverWait

    daemon, live, token = session
    browser.get(live.http + "/")
    wait = WebDriverWait(browser, 60, poll_frequency=0.2)
    wait.until(lambda b: _text(b, "banner").startswith("live"))
    assert _text(browser, "pumps-why").startswith("auto")  # why the pumps run as they do, beside the mode
    key = "sensor_failed:h2"
    wait.until(lambda b: any(r["state"] == "cleared_unacknowledged" and r["text"].startswith("cleared, unacknowledged"
                                                                                              + key) for r in _alarm_rows(b)))
    rows = _alarm_rows(browser)
    assert all(r["state"].endswith("_unacknowledged") for r in rows[:sum(r["state"].endswith("_unacknowledged")
                                                                       for r in rows)])  # waiting ones first
    assert "unacknowledged" in _text(browser, "alarms-waiting")
    status = daemon.ctl({"cmd": "status"})
    assert key not in status["alarms"] and any(r["alarm"] == key and r["state"] == "cleared_unacknowledged"
                                               for r in status["alarm_list"])  # qtsd ctl status agrees
    browser.find_element(By.ID, "token").send_keys(token)
    # the list is redrawn every cycle: find the button and press it in one go
    browser.execute_script(f'document.querySelector(\'#alarms button[data-ack="{key}"]\').click()')
    wait.until(lambda b: _text(b, "control-reply") == "accepted: ack")
    assert not any(r["alarm"] == key for r in daemon.ctl({"cmd": "status"})["alarm_list"])
    wait.until(lambda b: not any(key in r["text"] for r in _alarm_rows(b)))  # the next cycle's record says so


@pytest.mark.slow
def test_a_run_without_adaptation_says_so_and_its_page_offers_no_model_buttons(session, browser):
    from selenium.webdriver.support.ui import WebDriverWait

    _, live, token = session
    browser.get(live.http + "/")
    wait = WebDriverWait(browser, 40, poll_frequency=0.2)
    wait.until(lambda b: _text(b, "model").startswith("adaptation off: γa 0.250, γb 0.250 (configured)"))
    hidden = 'return document.getElementById("%s").offsetParent === null'
    assert not browser.execute_script(hidden % "control") and browser.execute_script(hidden % "model-control")
    code, reply = _post(live, {"cmd": "model", "action": "adopt"}, token)
    if code == 429:  # still backed off after another test's wrong token (qtsd.live.guard)
        time.sleep(BACKOFF_FIRST_S)
        code, reply = _post(live, {"cmd": "model", "action": "adopt"}, token)
    assert code == 409 and 'model adopt refused: model.adaptation is "off"' in reply["error"]


@pytest.mark.slow
def test_the_page_says_clearly_when_the_daemon_stops(session, browser):
    from selenium.webdriver.support.ui import WebDriverWait

    daemon, live, _ = session
    browser.get(live.http + "/")
    wait = WebDriverWait(browser, 40, poll_frequency=0.2)
    wait.until(lambda b: _text(b, "banner").startswith("live"))
    daemon.stop()  # SIGTERM: the run's last event is its stop
    wait.until(lambda b: _text(b, "banner").startswith("DAEMON STOPPED"))
    # and the pumps as the stop left them (the safe flows, 0 and 0 here), not the last cycle's flows and mode
    # (the stop event may reach the page a moment after the heartbeat that says the daemon stopped)
    wait.until(lambda b: _text(b, "pumps-why") == "safe state, written by the daemon's stop")
    assert _text(browser, "mode") == "safe"  # the last cycle's was auto
    assert _text(browser, "flow-A") == _text(browser, "flow-B") == "0.00 ml/s"
    live.stop()  # and when qtsd live itself goes away, the page says that too
    wait.until(lambda b: _text(b, "banner").startswith("NO DATA: qtsd live itself is not answering"))
