"""The live_factory fixture: `qtsd live` subprocesses (helpers.live_harness), each stopped after the test."""

import pytest

from helpers.live_harness import LiveProcess


@pytest.fixture
def live_factory(tmp_path):
    started = []

    def start(*args: str) -> LiveProcess:
        p = LiveProcess(tmp_path, *args)
        started.append(p)
        return p

    yield start
    for p in started:
        p.stop()

