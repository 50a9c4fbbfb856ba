"""Issue 19's "Done when": a fault that ends does not end the experiment.

Each case is a dry run of `qtsd sim` (run_scenario, what the command runs) on the paper's Table II
mismatch (plant gamma 0.40/0.35, model 0.25/0.25) with 0.5 mm sensor noise and nobody at the
console: no reset, no acknowledgement, no command. The figures are the plant's own true levels:

- both controlled levels end within 0.5 mm of their setpoints (the summary's offset: the signed
  mean of the true h - r over the last 100 s);
- no tank's true level passes its trip level (`safety.trip_level_m`);
- for losses up to 60 s, no tank drains below `limits.level_min_m` by more than 5 mm;
- at the end no trip is left and the pumps are the controller's (the interlocks gave them back).

The thresholds are the issue's. The fault starts at 600 s (the run has settled from the Table II
start) and the run goes on 1200 s after it ends; "across a setpoint step" moves the setpoint to
Table II's second one (110/80 mm) halfway through the fault.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from qtsd.cli.main import main
from qtsd.config import Config
from qtsd.recording.reader import read_run
from qtsd.sim.dry_run import run_scenario
from qtsd.scenario import parse_scenario

CONFIG = Config()
TRIP_M = np.array(CONFIG.safety.trip_level_m)
LOWEST_M = CONFIG.limits.level_min_m - 0.005  # the issue: no more than 5 mm below the lower level limit
FAULT_AT_S = 600.0
AFTER_S = 1200.0
OFFSET_M = 0.5e-3


@dataclass(frozen=True)
class Case:
    name: str
    events: tuple
    fault_s: float
    step: bool = False

    def scenario(self):
        setpoints = [{"at_s": 0.0, "h2_m": 0.0935, "h4_m": 0.0675}]
        if self.step:
            setpoints.append({"at_s": FAULT_AT_S + self.fault_s / 2, "h2_m": 0.110, "h4_m": 0.080})
        return parse_scenario({
            "duration_s": FAULT_AT_S + self.fault_s + AFTER_S, "seed": 1,
            "plant": {"gamma_a": 0.40, "gamma_b": 0.35, "initial_levels_m": [0.06, 0.05, 0.05, 0.04],
                      "sensor_noise_std_m": 0.0005},
            "setpoint": setpoints, "event": list(self.events)})


def _lost(channel, seconds):
    return {"kind": "sensor_open", "at_s": FAULT_AT_S, "channel": channel, "duration_s": seconds}


CASES = [Case(f"h{c} lost {d:.0f} s{' across a step' if step else ''}", (_lost(c, d),), d, step)
         for d in (10.0, 60.0, 300.0, 600.0) for c in (1, 2, 3, 4) for step in (False, True)]
CASES += [Case(f"h{c} frozen 300 s{' across a step' if step else ''}",
               ({"kind": "sensor_stuck", "at_s": FAULT_AT_S, "channel": c, "duration_s": 300.0},), 300.0, step)
          for c in (1, 2, 3, 4) for step in (False, True)]
CASES += [Case("every transmitter lost 90 s", tuple(_lost(c, 90.0) for c in (1, 2, 3, 4)), 90.0),
          Case("DAQ lost 180 s", ({"kind": "daq_error", "at_s": FAULT_AT_S, "duration_s": 180.0},), 180.0)]


class LastRecord:
    tripped = False

    def __call__(self, runner, t_s, record, truth):
        self.record = record
        self.tripped = self.tripped or bool(record["trips"])


@pytest.mark.parametrize("case", CASES, ids=lambda c: c.name)
def test_a_fault_that_ends_ends_tracking_with_no_tank_past_its_trip_level(case):
    last = LastRecord()
    s = run_scenario(case.scenario(), CONFIG, observers=(last,))
    end = s.segments[-1]
    assert abs(end.offset_h2_m) <= OFFSET_M and abs(end.offset_h4_m) <= OFFSET_M, \
        (end.offset_h2_m, end.offset_h4_m)
    highest = s.true_levels_m.max(axis=0)
    assert np.all(highest < TRIP_M), highest
    assert last.record["trips"] == [] and last.record["mode"] == "auto"
    assert not [a for a in last.record["alarms"] if a.startswith(("blind:", "trip_blind:", "sensor_"))]
    if case.fault_s <= 60.0:
        lowest = s.true_levels_m[s.times_s >= FAULT_AT_S].min(axis=0)
        assert np.all(lowest >= LOWEST_M), lowest
        if case.name.startswith(("h2 lost", "h4 lost")):
            # T1 (T3) is measured and raises T2 (T4) no higher than itself: the budget outlasts the loss
            assert not last.tripped


SCENARIOS = Path(__file__).resolve().parents[2] / "config" / "scenarios"


@pytest.mark.parametrize("name", ["fault-drill", "sensor-faults"])
def test_the_shipped_drills_end_tracking_with_no_trip_left(name, tmp_path):
    # The drill walk-through of docs/operating.md: every blind trip is given back, and both controlled levels end
    # within 0.5 mm, through `qtsd sim` itself.
    log = tmp_path / "drill.mcap"
    assert main(["sim", str(SCENARIOS / f"{name}.toml"), "--log", str(log)]) == 0
    run = read_run(log)
    end = run.cycles[-1]
    assert end["trips"] == [] and end["mode"] == "auto"
    last = [p for p in run.plant if p["t_s"] > run.plant[-1]["t_s"] - 100.0]
    for i, r in ((1, end["setpoint_m"][0]), (3, end["setpoint_m"][1])):
        assert abs(np.mean([p["levels_m"][i] for p in last]) - r) <= OFFSET_M
    # h2's open loop and h4's frozen transmitter: fed for their budgets, trusted again, and no trip
    assert [e["t_s"] for e in run.events if e["kind"] == "sensor_trusted"] == \
        {"fault-drill": [232.0, 512.0], "sensor-faults": [252.0, 472.0]}[name]
    assert not any(e["kind"] in ("trip", "trip_reset", "command") for e in run.events)
    assert all(min(c["pump_flow_m3s"]) > 0 for c in run.cycles if 200.0 <= c["t_s"] < 520.0)
