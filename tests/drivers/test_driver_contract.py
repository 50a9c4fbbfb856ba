"""The contract every driver keeps (drivers.base.Driver), checked on each against what is at its pins.

One test per promise, parametrised over every registered driver: sim (the
simulated tanks), daqnavi and comedi (their C doubles, tests/helpers/*.c),
adam (the emulated ADAM-4017+ and ADAM-4024 over a real pty). The loop and
the safety layer rely on exactly these promises (docs/safety.md, "When the DAQ is
lost"): a failure is a DriverError whose message starts with the driver's
name, a closed driver refuses I/O, close is safe twice, a driver reopens
after its device comes back. A new driver adds its rig (tests/helpers/rigs.py)
and its entry in RIGS.
"""

import math
import re

import pytest

from helpers.loop import SETPOINT_M, run_closed_loop
from helpers.rigs import CONTRACT_INPUTS_V, AdamRig, ComediRig, DaqNaviRig, SimRig
from drivers import REGISTRY, DriverError

RIGS = {
    "sim": lambda request: SimRig(),
    "daqnavi": lambda request: DaqNaviRig(request.getfixturevalue("region"),
                                          request.getfixturevalue("daqnavi_library"),
                                          request.getfixturevalue("monkeypatch")),
    "comedi": lambda request: ComediRig(request.getfixturevalue("region"),
                                        request.getfixturevalue("comedi_library")),
    "adam": lambda request: AdamRig(request.getfixturevalue("tmp_path")),
}
HARDWARE = [kind for kind in RIGS if kind != "sim"]
OTHER_INPUTS_V = (1.76, 0.88, 2.64, 3.52)


def test_every_registered_driver_has_a_rig():
    assert set(RIGS) == set(REGISTRY)


@pytest.fixture(params=list(RIGS))
def rig(request):
    r = RIGS[request.param](request)
    yield r
    r.close()


@pytest.fixture
def opened(rig):
    d = rig.make()
    d.open()
    rig.serve(CONTRACT_INPUTS_V)
    yield d
    d.close()


def _fails(rig, call, *args) -> str:
    with pytest.raises(DriverError) as e:
        call(*args)
    message = str(e.value)
    assert message.startswith(f"{rig.kind}: ") and "\n" not in message
    return message


def test_reads_the_four_inputs_and_writes_the_two_outputs_at_the_pins(rig, opened):
    assert opened.name == rig.kind
    v = opened.read_channels_v()
    assert isinstance(v, tuple) and len(v) == 4
    assert v == pytest.approx(CONTRACT_INPUTS_V, abs=rig.code_v)
    rig.serve(OTHER_INPUTS_V)
    assert opened.read_channels_v() == pytest.approx(OTHER_INPUTS_V, abs=rig.code_v)
    opened.write_outputs_v([2.5, 1.25])
    assert rig.written_v() == pytest.approx((2.5, 1.25), abs=1e-3)  # the ADAM-4024 takes volts to 1 mV


def test_a_read_the_device_fails_raises_driver_error_naming_the_driver_and_the_next_read_recovers(rig, opened):
    rig.fail_next_read()
    _fails(rig, opened.read_channels_v)
    rig.serve(CONTRACT_INPUTS_V)
    assert opened.read_channels_v() == pytest.approx(CONTRACT_INPUTS_V, abs=rig.code_v)


def test_a_write_the_device_fails_raises_driver_error_naming_the_driver(rig, opened):
    if rig.fail_next_write is None:
        pytest.skip(f"{rig.kind}: no write can fail but the refused ones below (its daq_error fails reads, README)")
    rig.fail_next_write()
    _fails(rig, opened.write_outputs_v, [1.0, 1.0])
    assert opened.read_channels_v() == pytest.approx(CONTRACT_INPUTS_V, abs=rig.code_v)


@pytest.mark.parametrize("bad", [[math.nan, 1.0], [1.0, math.inf]])
def test_a_non_finite_output_is_refused_before_the_pins(rig, opened, bad):
    opened.write_outputs_v([2.0, 1.5])
    _fails(rig, opened.write_outputs_v, bad)
    assert rig.written_v() == pytest.approx((2.0, 1.5), abs=1e-3)  # a NaN must never reach a pump


def test_a_closed_driver_refuses_io_closes_twice_and_reopens(rig):
    d = rig.make()
    _fails(rig, d.read_channels_v)  # never opened
    d.close()  # closing what was never opened is safe
    with d:  # the context manager opens and closes
        rig.serve(CONTRACT_INPUTS_V)
        d.read_channels_v()
    d.close()  # twice
    _fails(rig, d.read_channels_v)
    _fails(rig, d.write_outputs_v, [1.0, 1.0])
    d.open()
    assert d.read_channels_v() == pytest.approx(CONTRACT_INPUTS_V, abs=rig.code_v)
    d.close()


def test_an_unplugged_device_fails_reads_and_opens_until_it_is_back(rig, opened):
    if rig.unplug is None:
        pytest.skip(f"{rig.kind} has no cable to pull")
    assert opened.read_channels_v() == pytest.approx(CONTRACT_INPUTS_V, abs=rig.code_v)
    rig.unplug()
    assert re.search(rig.unplugged, _fails(rig, opened.read_channels_v))
    opened.close()
    assert re.search(rig.unplugged_open, _fails(rig, opened.open))
    rig.replug()
    rig.serve(OTHER_INPUTS_V)
    opened.open()
    assert opened.read_channels_v() == pytest.approx(OTHER_INPUTS_V, abs=rig.code_v)


def test_plant_truth_is_the_simulated_plant_and_none_for_a_real_daq(rig, opened):
    truth = opened.plant_truth()
    if rig.hardware:
        assert truth is None  # a real DAQ cannot know the water's true level
        return
    assert set(truth) == {"t_s", "levels_m", "flow_m3s"}
    # the levels the transmitters see (4 mA = 0 m, 20 mA = 0.25 m, no sensor noise)
    assert truth["levels_m"] == pytest.approx([0.0, 0.125, 0.1875, 0.0625], abs=1e-12)


@pytest.mark.parametrize("rig", HARDWARE, indirect=True)
def test_a_hardware_driver_reports_the_wall_time_of_its_last_read_and_write(rig, opened):
    assert opened.last_read_s == 0.0 and opened.last_write_s == 0.0
    opened.read_channels_v()
    opened.write_outputs_v([1.0, 1.0])
    assert 0.0 < opened.last_read_s < 1.0 and 0.0 < opened.last_write_s < 1.0


@pytest.mark.parametrize("rig", HARDWARE, indirect=True)
def test_closed_loop_on_the_simulated_plant_settles_within_half_a_millimetre(rig):
    # The simulated DAQ's own closed loop is the dry run (tests/sim/test_scenarios.py).
    driver = rig.make()
    driver.open()
    plant, records = run_closed_loop(rig.config, driver, rig.serve, rig.written_v, cycles=150)
    driver.close()
    assert all(r["fault"] is None for r in records)
    assert abs(plant.levels_m[1] - SETPOINT_M[0]) < 0.5e-3
    assert abs(plant.levels_m[3] - SETPOINT_M[1]) < 0.5e-3


def test_the_input_step_is_positive_or_unknown_and_a_move_of_more_than_it_shows(rig, opened):
    # The safety layer's stuck-sensor check (qtsd.safety) takes a repeated reading as possibly unmoved
    # only by less than this step: a move of 1.5 steps at the pins must change every reading, or a
    # level that moves would be taken for a frozen transmitter.
    step_v = opened.input_resolution_v
    assert step_v is None or (math.isfinite(step_v) and step_v > 0), step_v
    if step_v is None:
        return
    before = opened.read_channels_v()
    rig.serve(tuple(v + 1.5 * step_v for v in CONTRACT_INPUTS_V))
    after = opened.read_channels_v()
    assert all(a != b for a, b in zip(before, after)), (step_v, before, after)
