"""What docs/live.md states as defaults and bounds of `qtsd live` is what the command and its server use, and
the unit's exposure figure says which systemd and when (and is that systemd's figure)."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

from helpers.live_harness import followed_to_end

ROOT = Path(__file__).resolve().parents[2]
PAGE = re.sub(r"\s+", " ", (ROOT / "docs" / "live.md").read_text())


def test_the_defaults_the_page_gives_are_the_command_s():
    """"the page on http://127.0.0.1:8080/, Foxglove on ws://127.0.0.1:8765"; "`--max-clients` (default 8) requests
    in service, and apart from them `--max-streams` (default 16) page streams"."""
    from qtsd.cli.main import build_parser

    args = build_parser().parse_args(["live"])
    assert f"the page on http://{args.http}/, Foxglove on ws://{args.listen}" in PAGE
    assert f"`--max-clients` (default {args.max_clients}) requests in service" in PAGE
    assert f"`--max-streams` (default {args.max_streams}) page streams" in PAGE
    assert f"more than `--max-clients` requests (default {args.max_clients}) or `--max-streams` streams " \
           f"(default {args.max_streams})" in PAGE


def test_the_bounds_the_page_gives_are_the_server_s():
    """"A request must arrive whole, head and body, within 5 s of its connection"; "one gate thread reads every
    incoming request (at most 64 at a time; beyond that the oldest is dropped)"; "413: a request body over 4096
    bytes"; "A page whose stream falls 64 updates behind is dropped"."""
    from qtsd.live.http import MAX_BODY_BYTES, MAX_INCOMING, REQUEST_DEADLINE_S
    from qtsd.live.state import STREAM_QUEUE

    assert f"within {REQUEST_DEADLINE_S:g} s of its connection, however it drips" in PAGE
    assert f"(at most {MAX_INCOMING} at a time; beyond that the oldest is dropped)" in PAGE
    assert f"| 413 | a request body over {MAX_BODY_BYTES} bytes |" in PAGE
    assert f"A page whose stream falls {STREAM_QUEUE} updates behind is dropped" in PAGE


def test_the_trend_spans_are_the_page_s_with_15_minutes_the_default():
    """"over 5, 15 (the default), 30 or 60 minutes" - the choices of the page qtsd live serves."""
    html = (ROOT / "qtsd" / "live" / "page" / "index.html").read_text()
    options = re.findall(r'<option value="(\d+)"( selected)?>', html)
    minutes = [int(v) // 60 for v, _ in options]
    (default,) = [int(v) // 60 for v, chosen in options if chosen]
    assert minutes == [5, 15, 30, 60] and default == 15
    assert "over 5, 15 (the default), 30 or 60 minutes" in PAGE


@pytest.mark.slow
def test_the_live_unit_s_exposure_is_what_that_systemd_version_says():
    """"`systemd-analyze security --offline=yes` of systemd 252 rates it 1.1, "OK", on the 2-core sandbox on
    2026-12-21 (its test holds it at 2.0 at most)" """
    said = re.search(r"`systemd-analyze security --offline=yes` of systemd (\d+) rates it ([\d.]+), \"(\w+)\", "
                     r"on the [\w -]+ on (\d{4}-\d\d-\d\d)", PAGE)
    assert said, "the figure lost its version or its date"
    tool = shutil.which("systemd-analyze")
    if tool is None:
        pytest.skip("systemd-analyze is not installed here (Debian package systemd; .ci/run installs it)")
    version = subprocess.run([tool, "--version"], capture_output=True, text=True, timeout=30).stdout.split()[1]
    if version != said.group(1):
        pytest.skip(f"systemd {version} here, the page's figure is systemd {said.group(1)}'s")
    out = subprocess.run([tool, "security", "--offline=yes", str(ROOT / "systemd" / "qtsd-live.service")],
                         capture_output=True, text=True, timeout=60).stdout
    level = re.search(r"Overall exposure level for qtsd-live\.service: ([\d.]+) (\w+)", out)
    assert level and (level.group(1), level.group(2)) == (said.group(2), said.group(3)), out[-500:]


def test_the_page_loads_nothing_from_elsewhere_and_is_one_html_page_and_one_script():
    """"The page needs nothing installed on the viewing side and loads nothing from elsewhere (no CDN, no build
    step): one HTML page and one script, served by `qtsd live` itself." Every address the page's files name is a
    path of qtsd live's own server (a browser resolves "/x" against the page's origin; "//host/x" or "https://"
    would be another's), and the server serves those two files and no other."""
    from qtsd.live.http import PAGE_FILES, SECURITY_HEADERS

    page = ROOT / "qtsd" / "live" / "page"
    html, script = (page / "index.html").read_text(), (page / "live.js").read_text()
    assert sorted(name for name, _ in PAGE_FILES.values()) == ["index.html", "live.js"]
    assert sorted(p.name for p in page.iterdir()) == ["index.html", "live.js"]
    named = re.findall(r'(?:src|href|action)\s*=\s*"([^"]*)"', html) + re.findall(r"url\(([^)]*)\)", html + script)
    named += re.findall(r'(?:fetch|EventSource|import)\s*\(\s*["`]([^"`]*)', script)
    assert "/live.js" in named and "/api/stream" in named and "/api/state" in named
    assert all(u.startswith("/") and not u.startswith("//") for u in named), named
    assert not re.search(r"<script[^>]*>\s*[^<\s]", html) and html.count("<script") == 1  # the one script, no inline code
    assert not re.search(r"\bimport\b[^;]*\bfrom\b|\bimportScripts\b|@import", html + script)
    # the one absolute address in them is the SVG namespace, a name and no request
    assert re.findall(r"https?://[^\s\"'`)]+", html + script) == ["http://www.w3.org/2000/svg"]
    # and the browser is told so: a Content-Security-Policy of default-src 'self' (W3C CSP Level 3) blocks
    # any load from another origin should a later change add one
    assert SECURITY_HEADERS["Content-Security-Policy"].split(";")[0] == "default-src 'self'"


def test_every_metric_of_the_page_s_table_is_served_and_none_else(tmp_path):
    """The page's table of Prometheus metrics ("`qtsd_level_meters`, `qtsd_estimate_meters` [...] `qtsd_daemon_stopped`
    | | cycles read, how old the last one is, its `t_s`, 1 after the run's stop"): the families /metrics serves for a
    fault drill's log followed to its end, parsed with prometheus_client's own text parser. A dry run's records
    have no daemon timing (`start_error_s`, `cycle_s`), so those two gauges are the daemon's only; the rest are here,
    `qtsd_daemon_stopped` 1 after the stop and `qtsd_qp_solve_seconds` the last cycle's."""
    from prometheus_client.parser import text_string_to_metric_families

    from qtsd.config import Config
    from qtsd.live.metrics import make_registry, render
    from qtsd.recording.reader import read_run
    from qtsd.scenario import load_scenario
    from qtsd.sim.dry_run import run_scenario

    table = PAGE[PAGE.index("| metric | labels | what |"):PAGE.index("**Control from the page.**")]
    listed = set(re.findall(r"`(qtsd_[a-z_]+)`", table))
    log = tmp_path / "drill.mcap"
    run_scenario(load_scenario(ROOT / "config" / "scenarios" / "fault-drill.toml"), Config(), log_path=log)
    state = followed_to_end(log)
    families = {f.name: f for f in text_string_to_metric_families(render(make_registry(state)).decode())}
    counters = {f"{name}_total" for name, f in families.items() if f.type == "counter"}
    served = {name for name, f in families.items() if f.type != "counter"} | counters
    daemon_timing = {"qtsd_cycle_start_error_seconds", "qtsd_cycle_duration_seconds"}
    assert served == listed - daemon_timing, (served ^ (listed - daemon_timing))
    last = read_run(log).cycles[-1]
    assert "start_error_s" not in last and "cycle_s" not in last
    value = {name: f.samples[0].value for name, f in families.items() if len(f.samples) == 1}
    assert value["qtsd_daemon_stopped"] == 1.0 and value["qtsd_run_time_seconds"] == last["t_s"]
    assert value["qtsd_qp_solve_seconds"] == last["qp_solve_s"] and value["qtsd_cycles"] == 450


@pytest.mark.slow
def test_a_foxglove_client_that_does_not_keep_up_loses_its_oldest_messages_and_the_follower_never_waits(tmp_path):
    """"A client that does not keep up loses its oldest messages (the SDK's per-client backlog, 256 messages here);
    the follower never waits for one." A real WebSocket client (the websockets library, its receive queue held to
    one message, so it stops reading the socket: a stalled viewer) subscribes to /qtsd/cycle while 5,400 cycles
    are committed to the log as fast as the recorder writes them. The page's state reaches the last cycle all the
    same; when the client reads again, it has what the socket held, then a gap, then the newest messages, in order,
    up to the last."""
    import json
    import time

    from websockets.sync.client import connect

    from helpers.live_harness import LiveProcess

    from qtsd.config import Config
    from qtsd.recording.reader import read_run
    from qtsd.recording.writer import Recorder
    from qtsd.scenario import parse_scenario
    from qtsd.sim.dry_run import run_scenario

    (said,) = re.findall(r"the SDK's per-client backlog, (\d+) messages here", PAGE)
    hour = tmp_path / "hour.mcap"
    run_scenario(parse_scenario({"duration_s": 3600.0}), Config(), log_path=hour)
    source = read_run(hour)
    cycles = [dict(c, t_s=c["t_s"] + 3600.0 * k) for k in range(6) for c in source.cycles]  # 6 h of cycles
    log = tmp_path / "growing.mcap"
    live = LiveProcess(tmp_path, "--log", str(log))
    try:
        with Recorder(log, time.time_ns(), dict(source.metadata)) as rec:
            rec.write("/qtsd/cycle", cycles[0]["t_s"], cycles[0])
            rec.commit()
            with connect(live.ws, subprotocols=["foxglove.sdk.v1"], open_timeout=20, max_queue=1) as ws:
                channels: dict = {}
                while "/qtsd/cycle" not in channels:
                    msg = json.loads(ws.recv(timeout=20))
                    channels.update({c["topic"]: c["id"] for c in msg.get("channels", ())})
                ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 1, "channelId": channels["/qtsd/cycle"]}]}))
                time.sleep(0.5)
                for c in cycles[1:]:  # as the daemon does: write, commit
                    rec.write("/qtsd/cycle", c["t_s"], c)
                    rec.commit()
                last_s = cycles[-1]["t_s"]
                live.wait_for(lambda s: s["last"] and s["last"]["t_s"] == last_s, 60, "the last cycle on the page")
                time.sleep(1.0)
                got, texts = [], []  # texts: the server's text frames, to name what came instead (it failed once)
                while True:
                    try:
                        frame = ws.recv(timeout=3)
                    except TimeoutError:
                        break
                    if isinstance(frame, bytes):
                        got.append(json.loads(frame[13:])["t_s"])
                    else:
                        texts.append(frame[:200])
    finally:
        live.stop()
    assert got, f"no /qtsd/cycle message after the page had the last cycle; the server's text frames: {texts[-5:]}"
    assert got == sorted(got) and got[-1] == last_s and len(got) < len(cycles)  # in order, the newest, not all
    place = {c["t_s"]: k for k, c in enumerate(cycles)}
    gaps = [i for i in range(len(got) - 1) if place[got[i + 1]] != place[got[i]] + 1]
    assert len(gaps) == 1, gaps  # one run of lost messages: the oldest of the backlog's
    assert len(got) - 1 - gaps[0] >= int(said)  # the backlog's newest, all of them


def test_the_rig_s_split_is_the_recorded_configuration_s(tmp_path):
    """"the two pumps with their flows and the split of each to its two tanks (γa, γb of the recorded
    configuration)": a log whose configuration's model has γa 0.30, γb 0.35 gives the page those, not the
    defaults (the page draws pump A's (1 − γa) q1 to T1 and γa q1 to T4 from them, qtsd/live/page/live.js)."""
    from qtsd.config import parse_config
    from qtsd.scenario import parse_scenario
    from qtsd.sim.dry_run import run_scenario

    log = tmp_path / "run.mcap"
    run_scenario(parse_scenario({"duration_s": 40.0}), parse_config({"model": {"gamma_a": 0.30, "gamma_b": 0.35}}),
                 log_path=log)
    state = followed_to_end(log)
    limits = state.snapshot()["limits"]
    assert (limits["gamma_a"], limits["gamma_b"]) == (0.30, 0.35)


def test_the_stopped_viewer_s_figures_are_its_test_s():
    """"with `qtsd live` stopped (SIGSTOP) for 12 cycles, a daemon on the wall clock (`--speed 10`) had no overrun"
    - the cycles and the speed of tests/live/test_live_stopped.py, which shows it."""
    shown = (ROOT / "tests" / "live" / "test_live_stopped.py").read_text()
    cycles = int(re.search(r"^STOPPED_CYCLES = (\d+)$", shown, re.M).group(1))
    speed = float(re.search(r"^SPEED = ([\d.]+)", shown, re.M).group(1))
    said = re.search(r"with `qtsd live` stopped \(SIGSTOP\) for (\d+) cycles, a daemon on the wall clock "
                     r"\(`--speed ([\d.]+)`\) had no overrun, no skipped deadline", PAGE)
    assert said, "the page lost the stopped viewer's figures"
    assert (int(said.group(1)), float(said.group(2))) == (cycles, speed)
    assert "(tests/live/test_live_stopped.py)" in PAGE
