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
"""

from __future__ import annotations

from pathlib import Path

import pytest

from helpers.safety_golden import GOLDEN, SCENARIOS, as_line, decode, read, replay

FILES = sorted(GOLDEN.glob("*.jsonl.gz"))


def test_every_scenario_of_the_brief_has_its_golden_file():
    assert sorted(p.name.removesuffix(".jsonl.gz") for p in FILES) == sorted(SCENARIOS)


@pytest.mark.parametrize("path", FILES, ids=lambda p: p.name.removesuffix(".jsonl.gz"))
def test_the_layer_answers_as_e3d6390_did(path: Path):
    header, calls = read(path)
    assert header["commit"] == "e3d6390" and calls, f"{path.name}: not e3d6390's calls, or none"
    differences = []
    for index, call, answer, state in replay(header, calls):
        for what, now, then in (("answer", answer, as_line(call["answer"])), ("state", state, as_line(call["state"]))):
            if now != then:
                differences.append(f"call {index} ({call['call']}, t={_time(call)}): {what} now {now}, "
                                   f"e3d6390 gave {then}")
    assert not differences, (f"{path.name}: {len(differences)} of {len(calls)} calls answered otherwise; "
                             f"the first: {differences[0]}")


def _time(call) -> str:
    """The cycle's time, for a call given one first (screen, track_blind, settle)."""
    args = call["args"]
    return f"{args[0]} s" if args and isinstance(args[0], float) else "-"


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
