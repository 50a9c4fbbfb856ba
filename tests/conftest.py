import pytest

from helpers.shared import Region, build_double

pytest_plugins = ["helpers.lanes"]  # the slow-lane guard


@pytest.fixture(scope="session")
def comedi_library(tmp_path_factory):
    return build_double("comedi_double.c", tmp_path_factory.mktemp("comedi"), "libcomedi.so.0")


@pytest.fixture(scope="session")
def daqnavi_library(tmp_path_factory):
    return build_double("daqnavi_double.c", tmp_path_factory.mktemp("daqnavi"), "libbiodaq.so")


@pytest.fixture
def region(tmp_path):
    return Region(tmp_path / "device-region")


@pytest.fixture
def daemon_factory(tmp_path):
    """Start `qtsd run` subprocesses (service_harness.DaemonProcess); each is killed after the test."""
    from helpers.service_harness import DaemonProcess

    started = []

    def start(**kwargs):
        d = DaemonProcess(tmp_path, **kwargs)
        started.append(d)
        return d

    yield start
    for d in started:
        d.kill()


@pytest.fixture(scope="session")
def shipped_drills():
    """The shipped drills under `qtsd run --speed 50`, once a session (tests/helpers/drills.py)."""
    from helpers import drills

    yield drills.shipped_drills()
    drills.stop_drills(drills.shipped_drills())
