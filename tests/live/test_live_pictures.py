"""The live page's trends as a user reads them, in Debian's chromium (headless, through chromedriver).

- Time ticks: HH:MM:SS of the browser's local time at the records' wall-clock stamps (each record's
  MCAP log time: the run's start on the wall clock plus its t_s, qtsd.recording.writer). The browser
  is put in Asia/Kathmandu (UTC+05:45, the IANA tz database) through the DevTools protocol's
  Emulation.setTimezoneOverride: a page that ticked in UTC, or rounded its ticks in UTC, is off by
  45 minutes or ticks at odd local minutes.
- Where the page draws a tick or a limit is checked against the traces it draws: the h4 polyline's
  points are the log's last cycles, so their x against the cycles' stamps and their y against h2
  give the page's own axes (h4's: h2's sensor fails at the end); a tick's label must be the local time at its x, a limit's line must lie
  at its value's y.
- The limits and their names are the log's configuration (the recorded one, which `qtsd live` reads).
- Readouts that run into each other: the boxes (getBoundingClientRect) of every text of the rig, the
  trends and the state panel, at 1280x800, at 800x800 and at 1920x1080.
- The trends' text as large as the page's own (11 px): each label's and tick's font size as drawn, its
  computed font size times the scale of its svg on the screen (getScreenCTM), and the height of its box,
  at 800 and at 1920 px wide.
"""

from __future__ import annotations

from datetime import datetime
from zoneinfo import ZoneInfo

import numpy as np
import pytest

from helpers.live_harness import LiveProcess, start_browser
from qtsd.config import Config
from qtsd.recording.reader import read_run
from qtsd.scenario import parse_scenario
from qtsd.sim.dry_run import run_scenario

ZONE = "Asia/Kathmandu"
SIZES = ((1280, 800), (800, 800), (1920, 1080))
TREND_TEXT_PX = 11  # the page's svg text (index.html: `svg text { font: 11px ... }`), at least


@pytest.fixture(scope="module")
def followed_log(tmp_path_factory):
    """A finished 20-minute dry run followed by `qtsd live --log`: a setpoint step at 600 s, and h2's sensor
    open from 1100 s on, so that the rig ends with a tank "not measured" and the state panel with alarms."""
    tmp = tmp_path_factory.mktemp("pictures")
    log = tmp / "run.mcap"
    scenario = parse_scenario({"duration_s": 1200.0, "plant": {"sensor_noise_std_m": 0.0005},
                               "setpoint": [{"at_s": 0.0, "h2_m": 0.0935, "h4_m": 0.0675},
                                            {"at_s": 600.0, "h2_m": 0.120, "h4_m": 0.080}],
                               "event": [{"kind": "sensor_open", "at_s": 1100.0, "channel": 2, "duration_s": 200.0}]})
    run_scenario(scenario, Config(), log_path=log)
    live = LiveProcess(tmp, "--log", str(log))
    try:
        run = read_run(log)
        live.wait_for(lambda s: len(s["trend"]) == len(run.cycles), 60, "every cycle of the log")
        yield live, run
    finally:
        live.stop()


def _browser(width: int, height: int):
    b = start_browser(width, height)
    b.execute_cdp_cmd("Emulation.setTimezoneOverride", {"timezoneId": ZONE})
    return b


def _open(live, width=1280, height=800):
    from selenium.webdriver.support.ui import WebDriverWait

    b = _browser(width, height)
    b.get(live.http + "/")
    WebDriverWait(b, 40, poll_frequency=0.2).until(lambda d: d.execute_script(
        'const p = document.getElementById("trend-levels-h2"); return p && p.getAttribute("points").length > 0'))
    return b


def _read_page(live, read, width=1280, height=800):
    """What ``read(browser)`` returns from the page opened at this size; the browser is closed whatever happens."""
    b = _open(live, width, height)
    try:
        return read(b)
    finally:
        b.quit()


def _trend(b, svg: str) -> dict:
    """What the trend shows, read in one go (it is redrawn on every cycle and heartbeat)."""
    return b.execute_script(f'''
        const svg = document.getElementById("{svg}"), num = (e, a) => +e.getAttribute(a);
        const texts = (cls) => Array.from(svg.querySelectorAll("text." + cls)).map((e) =>
            ({{text: e.textContent, x: num(e, "x"), y: num(e, "y")}}));
        return {{points: document.getElementById("{svg}-" + ("{svg}" === "trend-levels" ? "h4" : "qa")).getAttribute("points"),
                 ticks: texts("tick-time"), labels: texts("limit-label"),
                 lines: Array.from(svg.querySelectorAll("line.limit-line")).map((e) => num(e, "y1"))}};''')


def _xy(points: str) -> np.ndarray:
    return np.array([[float(v) for v in p.split(",")] for p in points.split()])


@pytest.mark.slow
def test_the_time_ticks_are_the_local_clock_at_the_records_wall_stamps(followed_log):
    live, run = followed_log
    shown = _read_page(live, lambda b: _trend(b, "trend-levels"))
    xy = _xy(shown["points"])
    cycles = run.cycles[-len(xy):]  # the window's points: the log's last cycles
    wall_s = np.array([(run.start_epoch_ns + c["t_s"] * 1e9) / 1e9 for c in cycles])
    a, b0 = np.polyfit(wall_s, xy[:, 0], 1)
    assert np.abs(a * wall_s + b0 - xy[:, 0]).max() < 0.2  # x is the wall stamp, linearly
    ticks = shown["ticks"]
    assert len(ticks) >= 4, ticks
    zone = ZoneInfo(ZONE)
    for tick in ticks:
        at = datetime.fromtimestamp(round((tick["x"] - b0) / a), zone)
        assert tick["text"] == at.strftime("%H:%M:%S"), (tick, at)
    # the 15-minute window ticks every 2 minutes of the local clock (Kathmandu's even minutes are UTC's odd)
    assert all(t["text"].endswith(":00") and int(t["text"][3:5]) % 2 == 0 for t in ticks), ticks
    assert len({t["text"] for t in ticks}) == len(ticks)


@pytest.mark.slow
def test_each_limit_of_the_logs_configuration_is_a_line_at_its_value_with_its_name(followed_log):
    live, run = followed_log
    lim, trip = run.config.limits, run.config.safety.trip_level_m
    levels, flows = _read_page(live, lambda b: (_trend(b, "trend-levels"), _trend(b, "trend-flows")))
    xy = _xy(levels["points"])
    h4 = np.array([c["levels_m"][3] for c in run.cycles[-len(xy):]])
    slope, offset = np.polyfit(h4, xy[:, 1], 1)  # the page's own level axis, from the h4 it draws
    same = trip[1] == trip[3]  # the shipped default: both 0.195 m, one line named for both
    expected = {f"level min {lim.level_min_m * 1e3:.1f}": lim.level_min_m,
                f"level max {lim.level_max_m * 1e3:.1f}": lim.level_max_m,
                **({f"trip h2, trip h4 {trip[1] * 1e3:.1f}": trip[1]} if same else
                   {f"trip h2 {trip[1] * 1e3:.1f}": trip[1], f"trip h4 {trip[3] * 1e3:.1f}": trip[3]})}
    assert sorted(lb["text"] for lb in levels["labels"]) == sorted(expected)
    for label, y_line in zip(sorted(levels["labels"], key=lambda lb: expected[lb["text"]]),
                             sorted(levels["lines"], reverse=True)):
        value = expected[label["text"]]
        assert y_line == pytest.approx(slope * value + offset, abs=1.0)  # the line at its value
        assert abs(label["y"] - 4 - y_line) <= 2 * 13  # its name beside it (pushed at most two lines apart)
    assert sorted(lb["text"] for lb in flows["labels"]) == sorted(
        [f"flow min {lim.flow_min_m3s * 1e6:.2f}", f"flow max {lim.flow_max_m3s * 1e6:.2f}"])


_BOXES = '''
    const boxes = [];
    document.querySelectorAll("svg text, .kv span, header h1, #banner, #run, #alarms li").forEach((e) => {
      if (!e.textContent.trim() || (e.matches(".kv span") && e.querySelector("span"))) return;  // a wrapper: its inner span counts
      const r = e.getBoundingClientRect();
      if (r.width > 0 && r.height > 0) boxes.push({text: e.textContent, l: r.left, r: r.right, t: r.top, b: r.bottom,
                                                   where: e.closest("svg") ? e.closest("svg").id : "state"});
    });
    return {boxes, overflow: document.documentElement.scrollWidth - window.innerWidth};'''


@pytest.mark.slow
@pytest.mark.parametrize("width,height", SIZES)
def test_no_readout_runs_into_another(followed_log, width, height):
    live, _ = followed_log
    seen = _read_page(live, lambda b: b.execute_script(_BOXES), width, height)
    boxes = seen["boxes"]
    assert len(boxes) > 40  # the rig's readouts, the trends' ticks, labels and legends, the state panel
    assert "not measured" in [x["text"] for x in boxes] and any("sensor_failed:h2" in x["text"] for x in boxes)
    overlaps = [(p["text"], q["text"], p["where"]) for i, p in enumerate(boxes) for q in boxes[i + 1:]
                if min(p["r"], q["r"]) - max(p["l"], q["l"]) > 0.5 and min(p["b"], q["b"]) - max(p["t"], q["t"]) > 0.5]
    assert overlaps == [], overlaps
    assert seen["overflow"] <= 0  # nothing pushed beyond the window's right edge


_TREND_TEXT = '''
    return Array.from(document.querySelectorAll("#trend-levels text, #trend-flows text")).map((e) => {
      const r = e.getBoundingClientRect(), scale = e.getScreenCTM().a;
      return {text: e.textContent, cls: e.getAttribute("class"), drawn_px: parseFloat(getComputedStyle(e).fontSize) * scale,
              height: r.height};
    });'''


@pytest.mark.slow
@pytest.mark.parametrize("width,height", ((800, 800), (1920, 1080)))
def test_the_trends_labels_and_ticks_are_drawn_at_11_px_at_least(followed_log, width, height):
    """In an 800 px window the trends' svgs are about 750 px wide: drawn from a 1000-unit viewBox their 11 px
    text came out at 8 px. Every text of both trends (the unit, the legends, the value and time ticks, the
    limits' names) is measured as the browser drew it."""
    live, _ = followed_log
    texts = _read_page(live, lambda b: b.execute_script(_TREND_TEXT), width, height)
    kinds = {t["cls"] for t in texts}
    assert {"tick-value", "tick-time", "limit-label", "series", "unit"} <= kinds, kinds
    small = [(t["text"], round(t["drawn_px"], 1), round(t["height"], 1)) for t in texts
             if t["drawn_px"] < TREND_TEXT_PX - 0.01 or t["height"] < TREND_TEXT_PX]
    assert small == [], small
