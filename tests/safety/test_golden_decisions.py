"""Today's SafetyLayer answers every call of seven fault scenarios as the layer of commit e3d6390 did.

The safety layer was made faster in 8a81d69..7e4b80f; e3d6390 is the commit before. The golden files
(tests/data/safety-golden/, made by tests/helpers/safety_golden.py from e3d6390's tree) hold every call a
dry run's cycle made to that layer and what it answered. Each call is made again, in order, into a fresh
layer of today's tree and must answer the same: the decision (flows, mode, alarms, trips, events), the
screened levels, settle's reset, the events taken, and the state the cycle reads between the calls
(``restarted``, the active alarms with their details, the unacknowledged ones, the trips).

Floats are compared exactly: both sides are written as JSON with Python's float repr, the shortest
string that reads back as the same double, so two values are equal strings only when they are the same
double (0.0 and -0.0 differ; NaN equals NaN).

It can fail (run by hand on a scratch copy of the tree, 2026-12-21): the flow limit the clamp applies
1e-9 m^3/s lower (qtsd/safety/clamp.py, flow_max_m3s - 1e-9) fails six of the seven scenarios (the
decisions' flows), and the low alarm level 1e-9 m off (qtsd/safety/trips.py) fails two (the alarm and
its detail). A threshold that no recorded value comes within 1e-9 of cannot be seen by any recording:
1e-9 on the trip level, TREND_GAIN, DET_MARGIN, STEADY_RATE_M_S or STUCK_STEPS changes no answer here.
"""

from __future__ import annotations

import functools
from pathlib import Path

import pytest

from helpers.safety_golden import GOLDEN, SCENARIOS, as_line, decode, read, replay

read = functools.cache(read)  # each file decompressed and parsed once for the module's tests (none changes it)

FILES = sorted(GOLDEN.glob("*.jsonl.gz"))
TIMED = ("screen", "track_blind", "settle")  # the calls given the cycle's time first


def test_every_scenario_of_the_brief_has_its_golden_file():
    assert sorted(p.name.removesuffix(".jsonl.gz") for p in FILES) == sorted(SCENARIOS)


@pytest.mark.parametrize("path", FILES, ids=lambda p: p.name.removesuffix(".jsonl.gz"))
def test_the_layer_answers_as_e3d6390_did(path: Path):
    header, calls = read(path)
    assert header["commit"] == "e3d6390" and calls, f"{path.name}: not e3d6390's calls, or none"
    differences, t_s = [], None
    for index, call, answer, state in replay(header, calls):
        if call["call"] in TIMED:  # the cycle's time, to find the cycle in a dry run of the scenario
            t_s = call["args"][0]
        for what, now, then in (("answer", answer, as_line(call["answer"])), ("state", state, as_line(call["state"]))):
            if now != then:
                differences.append(f"call {index} ({call['call']}, cycle at t = {t_s} s): {what} now {now}, "
                                   f"e3d6390 gave {then}")
    assert not differences, (f"{path.name}: {len(differences)} of {len(calls)} calls answered otherwise; "
                             f"the first: {differences[0]}")


def test_the_golden_calls_reach_every_kind_of_decision():
    """The files are worth replaying: the e3d6390 layer tripped, held, went safe and gave channels back."""
    modes, trips, events, alarms = set(), set(), set(), set()
    for path in FILES:
        _, calls = read(path)
        for call in calls:
            alarms.update(k for k, _ in decode(call["state"]["alarms"]).items())
            trips.update(call["state"]["trips"])
            if call["call"] == "decide":
                decision = decode(call["answer"])
                modes.add(str(decision.mode))
                events.update(kind for kind, _ in decision.events)
            elif call["call"] == "take_events":
                events.update(kind for kind, _ in decode(call["answer"]))
    assert {"auto", "safe", "hold"} <= modes
    assert trips, "no tank's pumps were ever stopped"
    assert {"alarm", "alarm_cleared", "trip", "sensor_trusted"} <= events
    assert {"sensor_failed:h2", "sensor_stuck:h4", "sensor_implausible:h1", "trip_blind:T4",
            "model_gain_mismatch", "safe_state"} <= alarms
