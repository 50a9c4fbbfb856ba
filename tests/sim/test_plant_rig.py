"""qtsd.sim.hil.EmulatedRig: the plant side of the HIL dry run, frame by frame on a virtual clock.

Expected: the 4017+ reports the transmitter current in mA (4 mA + 16 mA x
h / 0.25 m); a pump drive of V volts gives 4e-6 (V - 0.5) m^3/s; scenario
events act on the plant side.
"""

import pytest

from drivers.adam_protocol import frame, parse_values, unframe
from qtsd.config import Config, parse_config
from qtsd.sim.hil import EmulatedRig
from qtsd.scenario import parse_scenario


def rig_with(events=(), config=None):
    t = [0.0]
    scenario = parse_scenario({"duration_s": 100.0, "plant": {"initial_levels_m": [0.06, 0.05, 0.05, 0.04]},
                               "event": list(events)})
    return EmulatedRig(scenario, config or Config(), clock=lambda: t[0]), t


def ask(rig, body, checksum=False):
    reply = rig.bus.feed(frame(body, checksum))
    return unframe(reply, checksum) if reply else None


def test_the_4017_reports_the_true_levels_as_loop_currents():
    rig, _ = rig_with()
    values = parse_values(ask(rig, "#01")[1:], 8)
    assert values[:4] == pytest.approx([4 + 16 * h / 0.25 for h in (0.06, 0.05, 0.05, 0.04)], abs=1e-3)
    assert values[4:] == [0.0] * 4  # nothing wired to channels 4-7


def test_the_4024_drives_the_plant_pumps():
    rig, t = rig_with()
    assert ask(rig, "#02C0+02.500") == "!02" and ask(rig, "#02C1+02.375") == "!02"
    assert rig.plant.plant_state()["flow_m3s"] == pytest.approx([8e-6, 7.5e-6])


def test_a_pump_failure_of_the_scenario_happens_on_the_plant_side():
    rig, t = rig_with([{"kind": "pump_fail", "at_s": 10.0, "pump": 2, "duration_s": 5.0}])
    ask(rig, "#02C0+02.500")
    ask(rig, "#02C1+02.500")
    t[0] = 12.0
    assert rig.plant.plant_state()["flow_m3s"] == pytest.approx([8e-6, 0.0])
    t[0] = 16.0
    assert rig.plant.plant_state()["flow_m3s"] == pytest.approx([8e-6, 8e-6])


def test_a_daq_error_of_the_scenario_is_a_silent_input_module():
    rig, t = rig_with([{"kind": "daq_error", "at_s": 5.0, "duration_s": 2.0}])
    t[0] = 6.0
    assert ask(rig, "#01") is None
    t[0] = 7.5
    assert ask(rig, "#01").startswith(">")


def test_the_watchdog_stops_the_plant_pumps_when_the_host_is_silent():
    rig, t = rig_with()
    assert ask(rig, "$02X00050") == "!02"  # 5.0 s
    ask(rig, "#02C0+03.000")
    t[0] = 4.0
    rig.bus.tick()
    assert rig.plant.plant_state()["flow_m3s"][0] == pytest.approx(1e-5)
    t[0] = 9.5  # 9.5 s after the last command: beyond 5 s
    rig.bus.tick()
    assert rig.ao.watchdog_tripped and rig.plant.plant_state()["flow_m3s"] == [0.0, 0.0]


def test_addresses_channels_and_checksum_come_from_an_adam_config():
    config = parse_config({"driver": {"kind": "adam", "input_address": 10, "output_address": 11,
                                      "input_channels": [4, 5, 6, 7], "output_channels": [2, 3], "checksum": True}})
    rig, _ = rig_with(config=config)
    assert ask(rig, "#0A") is None  # no checksum: silence
    values = parse_values(ask(rig, "#0A", checksum=True)[1:], 8)
    assert values[:4] == [0.0] * 4 and values[4] == pytest.approx(4 + 16 * 0.06 / 0.25, abs=1e-3)
    assert ask(rig, "#0BC2+02.500", checksum=True) == "!0B"
    assert rig.plant.plant_state()["flow_m3s"][0] == pytest.approx(8e-6)


def test_emulator_answers_per_the_protocol_and_is_silent_on_bad_frames():
    rig, _ = rig_with()
    assert ask(rig, "$01M") == "!014017P" and ask(rig, "$02M") == "!024024"
    assert ask(rig, "$01Z") == "?01"  # a command the module does not know
    assert ask(rig, "#02C0+12.000") == "?02"  # beyond the 0-10 V range: refused, output unchanged
    assert ask(rig, "$026C0") == "!02+00.000"
    assert ask(rig, "$02X00123") == "!02" and ask(rig, "$02X1") == "!020123"
    assert ask(rig, "#05") is None  # no module at 05
    assert rig.bus.feed(b"\xff\xfe#01\r") == b""  # not ASCII
    assert rig.bus.feed(b"~**\r") == b""  # host OK never gets a reply
