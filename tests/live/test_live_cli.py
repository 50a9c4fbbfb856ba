"""`qtsd live`'s refusals, each one line and exit status 2 before anything is served; the read-only server;
the bound on a page's stream."""

from __future__ import annotations

import json
import math
import threading
import urllib.error
import urllib.request

import pytest

from helpers.live_harness import write_token
from qtsd.cli.main import main


def _refused(capsys, argv: list[str]) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("qtsd live: ") and err.count("\n") == 1, err
    return err


def test_a_token_file_that_every_user_can_read_is_refused(tmp_path, capsys):
    token = tmp_path / "token"
    write_token(token, mode=0o644)
    err = _refused(capsys, ["live", "--log-dir", str(tmp_path), "--allow-control", "--token-file", str(token)])
    assert "mode 0644 lets every user read it" in err and "operators' group" in err
    write_token(token, mode=0o640, token="short")
    assert "at least 16 characters" in _refused(capsys, ["live", "--log-dir", str(tmp_path), "--allow-control",
                                                         "--token-file", str(token)])
    assert "cannot read" in _refused(capsys, ["live", "--log-dir", str(tmp_path), "--allow-control",
                                              "--token-file", str(tmp_path / "absent")])


@pytest.mark.parametrize("argv, why", [
    (["--http", "0.0.0.0:8080"], "not a loopback address; add --allow-remote"),
    (["--listen", "192.0.2.1:8765"], "not a loopback address; add --allow-remote"),
    (["--http", "8080"], "give HOST:PORT"),
    (["--http", "127.0.0.1:http"], "is not a number"),
    (["--http", "127.0.0.1:70000"], "0 to 65535"),
    (["--allow-control"], "--allow-control needs --token-file"),
    (["--token-file", "x"], "--token-file goes with --allow-control"),
])
def test_bad_options_are_refused_in_one_line(tmp_path, capsys, argv, why):
    assert why in _refused(capsys, ["live", "--log-dir", str(tmp_path), *argv])


def test_without_a_log_it_says_which_options_give_one(capsys):
    assert "--log-dir DIR" in _refused(capsys, ["live"])


def test_a_read_only_live_view_refuses_control_requests(tmp_path):
    from qtsd.live.http import LiveHTTPServer
    from qtsd.live.metrics import make_registry
    from qtsd.live.state import LiveState

    state = LiveState()
    server = LiveHTTPServer(("127.0.0.1", 0), state, make_registry(state), None, 4)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        req = urllib.request.Request(f"http://127.0.0.1:{server.server_address[1]}/api/control", method="POST",
                                     data=b'{"cmd": "reset"}', headers={"Content-Type": "application/json"})
        with pytest.raises(urllib.error.HTTPError) as refused:
            urllib.request.urlopen(req, timeout=10)
        assert refused.value.code == 403
        assert "read-only" in json.loads(refused.value.read())["error"]
        with urllib.request.urlopen(f"http://127.0.0.1:{server.server_address[1]}/api/state", timeout=10) as r:
            state_json = json.loads(r.read())
        assert state_json["control"] is False and state_json["freshness"]["stale"]  # no data yet: said so
    finally:
        server.shutdown()
        server.server_close()


def test_a_page_that_does_not_read_its_stream_is_dropped_not_waited_for():
    from qtsd.live.follow import LogMessage
    from qtsd.live.state import STREAM_QUEUE, LiveState

    state = LiveState()
    page = state.subscribe()
    nan = math.nan
    for k in range(STREAM_QUEUE + 1):
        record = {"t_s": 4.0 * k, "cycle": k, "levels_m": [0.1, nan, 0.1, 0.1], "setpoint_m": [0.1, 0.07],
                  "pump_flow_m3s": [1e-5, 5e-6], "alarms": [], "trips": [], "qp_status": "UNCONSTRAINED"}
        state.on_message(LogMessage("/qtsd/cycle", k, b"{}", record, float(k)))
    assert page.dropped and page.queue.qsize() == STREAM_QUEUE  # bounded: the rest was not queued
    assert state.snapshot()["last"]["levels_m"][1] is None  # an unknown level stays unknown, never 0


def _cycle(k: int, t_s: float):
    from qtsd.live.follow import LogMessage

    record = {"t_s": t_s, "cycle": k, "levels_m": [0.1, 0.1, 0.1, 0.1], "setpoint_m": [0.1, 0.07],
              "pump_flow_m3s": [1e-5, 5e-6], "alarms": [], "trips": [], "qp_status": "UNCONSTRAINED"}
    return LogMessage("/qtsd/cycle", k, b"{}", record, t_s)


def test_data_that_stop_arriving_are_called_stale_after_three_usual_intervals():
    from qtsd.live.state import LiveState

    state = LiveState()
    for k in range(6):  # a cycle every 2 s of wall time (as read)
        state.on_message(_cycle(k, 100.0 + 2.0 * k))
    last = 110.0
    assert not state.freshness(last + 5.9)["stale"]
    late = state.freshness(last + 6.1)
    assert late["stale"] and not late["stopped"] and abs(late["age_s"] - 6.1) < 1e-9  # not advancing


def test_a_daemon_that_cannot_be_reached_is_a_502_with_the_reason(tmp_path):
    from qtsd.live.http import Control, LiveHTTPServer
    from qtsd.live.metrics import make_registry
    from qtsd.live.state import LiveState

    state = LiveState(control=True)
    control = Control("a-token-of-the-operators-0123456789", str(tmp_path / "no.sock"))
    server = LiveHTTPServer(("127.0.0.1", 0), state, make_registry(state), control, 4)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        req = urllib.request.Request(f"http://127.0.0.1:{server.server_address[1]}/api/control", method="POST",
                                     data=b'{"cmd": "reset"}', headers={
                                         "Content-Type": "application/json",
                                         "Authorization": "Bearer a-token-of-the-operators-0123456789"})
        with pytest.raises(urllib.error.HTTPError) as refused:
            urllib.request.urlopen(req, timeout=10)
        assert refused.value.code == 502
        assert "no control socket (is qtsd running?" in json.loads(refused.value.read())["error"]
    finally:
        server.shutdown()
        server.server_close()
