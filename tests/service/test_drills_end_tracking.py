"""Issue 19's word on the shipped drills under the daemon: `qtsd run --scenario ... --speed 50` on the
simulated plant, with the operator setting the drill's setpoint (the daemon ignores a scenario's
setpoints: see the drill's own comment), ends within 0.5 mm of it (signed mean of the true level over
the last 100 s), with no trip and no tank past its trip level, and with nobody acknowledging or
resetting anything. The runs are the session's one run of each drill (tests/helpers/drills.py), which
tests/service/test_service.py reads too. The dry runs of the same drills: tests/sim/test_faults_that_end.py."""

from __future__ import annotations

import numpy as np
import pytest

from helpers.drills import DRILLS
from qtsd.config import Config


@pytest.mark.slow
@pytest.mark.parametrize("name", DRILLS)
def test_a_shipped_drill_ends_tracking_under_the_daemon_at_speed_50(shipped_drills, name):
    drill = shipped_drills[name]
    (setpoint,) = drill.scenario.setpoint
    log = drill.finished_log()  # --cycles: it stops by itself
    plant, cycles_logged = log["/qtsd/sim/plant"], log["/qtsd/cycle"]
    t = np.array([p["t_s"] for p in plant])
    levels = np.array([p["levels_m"] for p in plant])
    last = t >= t[-1] - 100.0
    offsets_m = levels[last][:, [1, 3]].mean(axis=0) - [setpoint.h2_m, setpoint.h4_m]
    assert np.all(np.abs(offsets_m) <= 0.0005), offsets_m
    trip_m = np.array(Config().safety.trip_level_m)
    assert np.all(levels.max(axis=0) < trip_m), levels.max(axis=0)
    assert not any(c["trips"] for c in cycles_logged)
    assert not [e for e in log["/qtsd/event"] if e["kind"] == "command" and e.get("data", {}).get("command") != "setpoint"]
