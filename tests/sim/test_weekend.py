"""Three unattended days (issue 19): config/scenarios/weekend.toml through `qtsd sim`.

The scenario is the Table II mismatch with sensor noise, a glitch or two a day (transmitters lost
for 45-200 s, one frozen for 2 min, the DAQ lost for a minute, a pump failing for 30 s each day
but the second) and a setpoint change a day; nobody resets or acknowledges anything. The issue's
bar: both controlled levels within 1 mm of their setpoints for at least 97 % of the plant time after
the first hour. The share is computed here from the log's own truth (/qtsd/sim/plant) and
setpoints, and must be what `qtsd sim` printed. 64,800 cycles: the slowest test of its folder
(about 25 s for the run and 25 s for the replay on an idle 2-core machine).
"""

from __future__ import annotations

import re

import numpy as np
import pytest

from helpers.weekend import weekend_run
from qtsd.tools.replay import replay

pytestmark = pytest.mark.slow  # three days of plant time, and its replay (tests/helpers/lanes.py)

BAR = 0.97
FIRST_HOUR_S = 3600.0


@pytest.fixture(scope="module")
def weekend():
    return weekend_run()  # one run a session, shared (tests/helpers/weekend.py)


def test_three_unattended_days_track_within_1_mm_at_least_97_percent_of_the_time(weekend):
    printed, run = weekend
    assert run.plant[-1]["t_s"] >= 3 * 86400 - 4.0  # three whole days ran
    setpoints = {c["t_s"]: c["setpoint_m"] for c in run.cycles}
    after = [p for p in run.plant if p["t_s"] >= FIRST_HOUR_S]
    within = [abs(p["levels_m"][1] - setpoints[p["t_s"]][0]) <= 1e-3 and abs(p["levels_m"][3] - setpoints[p["t_s"]][1]) <= 1e-3
              for p in after]
    share = float(np.mean(within))
    assert share >= BAR, share
    auto = float(np.mean([c["mode"] == "auto" for c in run.cycles if c["t_s"] >= FIRST_HOUR_S]))
    line = re.search(r"within 1 mm of the setpoint ([\d.]+)% of the time, in auto ([\d.]+)%", printed)
    assert line, printed
    assert float(line.group(1)) == pytest.approx(100 * share, abs=0.05)
    assert float(line.group(2)) == pytest.approx(100 * auto, abs=0.05)
    # Every glitch was met and handed back: the interlocks released and nobody reset anything.
    kinds = [e["kind"] for e in run.events]
    transmitter_faults = kinds.count("sensor_open") + kinds.count("sensor_stuck")
    assert transmitter_faults == 5 and kinds.count("sensor_trusted") == transmitter_faults
    assert kinds.count("trip") >= 1 and kinds.count("trip_released") == kinds.count("trip")
    assert "trip_reset" not in kinds and "command" not in kinds
    assert run.cycles[-1]["trips"] == []


def test_a_replay_of_the_three_days_gives_back_every_command(weekend):
    _, run = weekend
    report = replay(run)
    assert report.reproduced and report.compared == len(run.cycles) - report.coasted
