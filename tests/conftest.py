import pytest

from doubles.shared import Region, build_double


@pytest.fixture(scope="session")
def comedi_library(tmp_path_factory):
    return build_double("comedi_double.c", tmp_path_factory.mktemp("comedi"), "libcomedi.so.0")


@pytest.fixture(scope="session")
def daqnavi_library(tmp_path_factory):
    return build_double("daqnavi_double.c", tmp_path_factory.mktemp("daqnavi"), "libbiodaq.so")


@pytest.fixture
def region(tmp_path):
    return Region(tmp_path / "device-region")
