"""A dry run's setpoint schedule (qtsd.sim.dry_run.setpoint_schedule) gives, at every time, the setpoint
Scenario.setpoint_at gives: the last entry at or before it, the first before any. On every shipped scenario
and one of many entries, at each entry's time, just before and after it, at every cycle of a run, past the
end, before 0 and at NaN."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from qtsd.scenario import DEFAULT_SCENARIO, load_scenario
from qtsd.sim.dry_run import setpoint_schedule

ROOT = Path(__file__).resolve().parents[2]
SHIPPED = sorted((ROOT / "config" / "scenarios").glob("*.toml"))
MANY = DEFAULT_SCENARIO.model_copy(update={"duration_s": 5000.0, "setpoint": [
    DEFAULT_SCENARIO.setpoint[0].model_copy(update={"at_s": 10.0 * k, "h2_m": 0.05 + 0.001 * k, "h4_m": 0.06 - 0.0002 * k})
    for k in range(200)]})


@pytest.mark.parametrize("scenario", [*SHIPPED, "many"], ids=lambda p: getattr(p, "stem", p))
def test_the_schedule_is_setpoint_at(scenario):
    sc = MANY if scenario == "many" else load_scenario(scenario)
    at = setpoint_schedule(sc)
    times = [s.at_s + d for s in sc.setpoint for d in (-1e-9, 0.0, 1e-9, 2.0)]
    times += list(np.arange(0.0, sc.duration_s + 8.0, 4.0)) + [-4.0, -0.0, 1e12, math.inf, -math.inf, math.nan]
    wrong = [(t, at(t), (sp.h2_m, sp.h4_m)) for t in times
             if at(t) != ((sp := sc.setpoint_at(t)).h2_m, sp.h4_m)]
    assert not wrong, f"{len(wrong)} times differ; the first (t, schedule, setpoint_at): {wrong[0]}"
