"""qtsd.safety.keys: one key type for alarms, which still reads and compares as the text the log,
the status, `qtsd ctl ack` and the live page have always used (docs/safety.md, "Alarms and what the status says": e.g. trip_blind:T2)."""

from __future__ import annotations

import orjson
import pytest

from qtsd.config import Config
from qtsd.safety.alarms import AlarmRegister
from qtsd.safety.keys import TRIP_BLIND, AlarmKey
from qtsd.safety.layer import SafetyLayer


def test_a_key_is_its_kind_and_subject_and_equal_to_its_text():
    key = AlarmKey.of("trip_blind", "T2")
    assert key == "trip_blind:T2" and hash(key) == hash("trip_blind:T2")
    assert (key.kind, key.subject) == ("trip_blind", "T2")
    assert AlarmKey.of("safe_state").subject is None and AlarmKey.parse("cycle_overrun").kind == "cycle_overrun"
    assert TRIP_BLIND[1] == key
    assert orjson.dumps([key]) == b'["trip_blind:T2"]'  # what the log's JSON holds


def test_a_kind_with_a_colon_is_refused_with_its_name():
    with pytest.raises(ValueError, match="'trip:blind'"):
        AlarmKey.of("trip:blind", "T2")


def test_the_register_and_the_layer_take_the_names_callers_pass_as_text():
    register = AlarmRegister(lambda e: None)
    register.set(AlarmKey.of("blind", "T2"), True, "why")
    assert register.state("blind:T2") == "active_unacknowledged"
    register.acknowledge("blind:T2")
    assert register.state(AlarmKey.of("blind", "T2")) == "active_acknowledged"
    layer = SafetyLayer(Config())
    layer.set_alarm("cycle_overrun", True, "late")
    assert layer.alarms == {"cycle_overrun": "late"}
    d = layer.decide("auto", (1e-5, 1e-5), [0.10, 0.197, 0.10, 0.07], False)
    assert d.trips == ["high_high:T2"] and "cycle_overrun" in d.alarms
