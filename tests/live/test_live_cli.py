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


def _token_refusal(tmp_path, mode: int = 0o640, token: str | None = None) -> str:
    """`qtsd live` given the token file, its own code in this process: one that takes it starts serving (in
    a thread of its own here, so the test fails within 30 s instead of hanging)."""
    from helpers.fuzz_toml import run_cli

    path = tmp_path / "token"
    path.unlink(missing_ok=True)
    write_token(path, mode=mode, token=token)
    argv = ["live", "--log-dir", str(tmp_path), "--http", "127.0.0.1:0", "--listen", "127.0.0.1:0",
            "--allow-control", "--token-file", str(path)]
    done: list = []
    refusal = threading.Thread(target=lambda: done.append(run_cli(argv)), daemon=True)
    refusal.start()
    refusal.join(30)
    assert done, "qtsd live took the token file and served"
    status, out, err, escaped = done[0]
    assert escaped is None and status == 2 and err.startswith("qtsd live: ") and err.count("\n") == 1, \
        (status, out, err, escaped)
    return err


@pytest.mark.parametrize("mode, why", [
    (0o644, "mode 0644 lets every other user read it;"),
    (0o602, "mode 0602 lets every other user write it;"),  # the red team's: it was refused "for reading"
    (0o606, "mode 0606 lets every other user read and write it;"),
    (0o660, "mode 0660 lets its group write it;"),
    (0o666, "mode 0666 lets every other user read and write it, and lets its group write it;"),
])
def test_a_token_file_others_may_read_or_write_is_refused_saying_exactly_what_they_may(tmp_path, mode, why):
    err = _token_refusal(tmp_path, mode)
    assert why in err and "operators' group" in err and "chmod 0640" in err


@pytest.mark.parametrize("token", ["aaaaaaaaaaaaaaaa", "a-token-of-the-operators-0123456789",
                                   "3q2+7wAAAAAAAAAAAAAAAAAAAAAAAAAA",  # head -c 24 /dev/urandom | base64: no check
                                   "qtsd-live-" + "a" * 43 + ".aaaaaa",  # the form, by hand: its check is wrong
                                   "short"])
def test_a_token_qtsd_did_not_make_is_refused_however_long(tmp_path, token):
    err = _token_refusal(tmp_path, token=token)
    assert "not a token made by qtsd live --new-token FILE" in err


def test_new_token_writes_a_fresh_token_of_mode_0600_that_qtsd_live_accepts(capsys, tmp_path):
    import os
    import stat

    from qtsd.live.app import read_token

    first, second = tmp_path / "first", tmp_path / "second"
    old_umask = os.umask(0)  # the mode is 0600 whatever the umask
    try:
        assert main(["live", "--new-token", str(first)]) == 0
    finally:
        os.umask(old_umask)
    assert main(["live", "--new-token", str(second)]) == 0
    assert "chgrp qtsd-operators" in capsys.readouterr().out
    assert stat.S_IMODE(first.stat().st_mode) == 0o600
    token = first.read_text().strip()
    assert read_token(str(first)) == token and token.startswith("qtsd-live-") and len(token) == 60
    assert second.read_text() != first.read_text()  # 256 bits from secrets: never the same twice
    assert "exists; remove it first" in _refused(capsys, ["live", "--new-token", str(first)])
    assert first.read_text().strip() == token  # an existing token is never overwritten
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
    (["--allow-host", "evil.example:8080"], "--allow-host 'evil.example:8080': give a host name or an address "
                                            "without port or scheme"),
    (["--allow-host", "http://lab-pc"], "without port or scheme"),
    (["--allow-host", "lab_pc"], "not a host name"),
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
    from qtsd.live.guard import new_token
    from qtsd.live.http import Control, LiveHTTPServer
    from qtsd.live.metrics import make_registry
    from qtsd.live.state import LiveState

    state = LiveState(control=True)
    token = new_token()
    control = Control(token, str(tmp_path / "no.sock"))
    server = LiveHTTPServer(("127.0.0.1", 0), state, make_registry(state), control, 4)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    try:
        req = urllib.request.Request(f"http://127.0.0.1:{server.server_address[1]}/api/control", method="POST",
                                     data=b'{"cmd": "reset"}', headers={
                                         "Content-Type": "application/json",
                                         "Authorization": f"Bearer {token}"})
        with pytest.raises(urllib.error.HTTPError) as refused:
            urllib.request.urlopen(req, timeout=10)
        assert refused.value.code == 502
        assert "no control socket (is qtsd running?" in json.loads(refused.value.read())["error"]
    finally:
        server.shutdown()
        server.server_close()


@pytest.mark.slow
def test_live_on_a_log_directory_that_does_not_exist_says_so_and_waits_for_it(live_factory, tmp_path):
    missing = tmp_path / "no-such-dir"
    live = live_factory("--log-dir", str(missing))
    assert f"qtsd live: warning: --log-dir {missing} does not exist (yet)" in live.output()
    state = live.wait_for(lambda s: "does not exist" in s["freshness"]["status"] and s, 20, "the missing directory")
    assert state["freshness"]["status"] == f"waiting for a log in {missing}: {missing} does not exist (yet)"
