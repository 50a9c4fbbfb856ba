"""The results check of tests/helpers/records_digest.py: it tells a changed result from an unchanged one."""

from __future__ import annotations

from helpers.records_digest import differences, digest


def test_an_unchanged_tree_gives_the_same_digest_and_a_changed_value_is_named_with_its_run_and_field():
    once = digest(only={"priority-h2"})
    again = digest(only={"priority-h2"})
    assert set(once) == {"priority-h2", "priority-h2 (in memory)"} and len(once["priority-h2"]) > 100
    assert differences(once, again) == []
    i = next(i for i, (topic, _) in enumerate(again["priority-h2"]) if topic == "/qtsd/cycle" and i > 40)
    record = again["priority-h2"][i][1]  # a pump's flow one step of the log's 1e-12 m^3/s off
    again["priority-h2"][i] = ["/qtsd/cycle", dict(record, pump_flow_m3s={k: v + 1e-12 for k, v in record["pump_flow_m3s"].items()})]
    (line,) = differences(once, again)
    assert line.startswith(f"priority-h2: message {i} (/qtsd/cycle) differs in ['pump_flow_m3s']"), line
    del again["priority-h2 (in memory)"][-1]
    assert any("in memory" in line and "messages in the reference" in line for line in differences(once, again))
