"""The screen of a quiet cycle (every reading NE43 OK, finite and changed, no channel on its way back, none
of the channels' alarms on: qtsd.safety.channel.screen_quiet, the four channels at once) answers as the
four channels' own screens do.

Each scenario is dry-run with the quiet screen; every call its cycles made to the layer is then made again
into a fresh layer whose quiet screen is off (SensorScreen._quiet always False: every cycle through
ChannelScreen.screen), and must answer the same, and leave the same state the cycle reads (the golden
files' comparison, tests/helpers/safety_golden.py). The two fault scenarios with noise have quiet cycles
whose jump check holds a reading back (a transmitter's step), so the quiet screen's alarm is compared too.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from helpers.safety_golden import as_line, record, replay
from qtsd.safety import channel, sensors

TREE = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("scenario", ["fault-drill", "sensor-faults"])
def test_a_quiet_cycle_is_screened_as_the_four_channels_screen_it(scenario, monkeypatch):
    taken = {"cycles": 0, "held": 0}
    quiet = channel.screen_quiet

    def counted(*args):
        levels = quiet(*args)
        taken["cycles"] += 1
        taken["held"] += sum(h != h for h in levels)  # NaN: a reading held back
        return levels

    monkeypatch.setattr(sensors, "screen_quiet", counted)
    header, *calls = record(scenario, None, TREE)
    assert taken["cycles"] > 300 and taken["held"] >= 2, taken  # the quiet screen ran, and held jumps back
    monkeypatch.setattr(sensors.SensorScreen, "_quiet", lambda self, reading: False)
    differences = [f"call {index} ({call['call']}): {what}" for index, call, answer, state in replay(header, calls)
                   for what, now, then in (("answer", answer, as_line(call["answer"])),
                                           ("state", state, as_line(call["state"]))) if now != then]
    assert not differences, f"{len(differences)} of {len(calls)} calls answered otherwise; the first: {differences[0]}"
