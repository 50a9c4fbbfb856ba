"""The runner's protocols (qtsd.runtime.protocols) fit what qtsd really runs it with.

Each protocol member must exist on every implementation with the parameters the runner and the
cycle pass (names and defaults as the protocol declares them), so a renamed parameter or a
method that went missing fails here, not in a daemon on the plant.
"""

import inspect

import pytest

from qtsd.config import Config
from qtsd.control.controller import build_controller
from qtsd.recording.rotation import RotatingRecorder
from qtsd.recording.writer import Recorder as McapRecorder
from qtsd.runtime.clock import MonotonicClock, VirtualClock
from qtsd.runtime.protocols import Clock, Controller, Recorder
from qtsd.runtime.runner import NoRecorder
from qtsd.recording.rotation import SingleFileRecorder


def _members(protocol) -> list[str]:
    return [name for name, value in vars(protocol).items() if callable(value) and not name.startswith("_")]


def _fits(implementation, protocol) -> None:
    for name in _members(protocol):
        wanted = inspect.signature(getattr(protocol, name))
        got = inspect.signature(getattr(implementation, name))
        for parameter in wanted.parameters.values():
            assert parameter.name in got.parameters, f"{implementation.__name__}.{name} lacks {parameter.name}"
            if parameter.default is not inspect.Parameter.empty:
                assert got.parameters[parameter.name].default == parameter.default, (implementation, name)


@pytest.mark.parametrize("kind", ["mpc", "lqr"])
def test_both_controllers_are_controllers(kind):
    controller = build_controller(Config(), kind)
    assert isinstance(controller, Controller)
    _fits(type(controller), Controller)


@pytest.mark.parametrize("recorder", [McapRecorder, RotatingRecorder, SingleFileRecorder, NoRecorder])
def test_every_recorder_the_runner_is_given_is_a_recorder(recorder):
    _fits(recorder, Recorder)


def test_both_clocks_are_clocks():
    for clock in (VirtualClock(4.0), MonotonicClock(4.0)):
        assert isinstance(clock, Clock)
        _fits(type(clock), Clock)
