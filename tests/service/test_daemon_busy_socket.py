"""A second daemon on a socket another qtsd serves is refused before it touches anything (issue 24).

In-process: the real Daemon, control socket, recorder and simulated DAQ. The first daemon serves the
socket; the second is refused with one line, and has not opened its DAQ, written an output, nor made a log.
On a rig the second's DAQ is the first's: safe outputs written by a refused start would stop the pumps of
the running experiment.
"""

from __future__ import annotations

import pytest

from drivers import make_driver
from qtsd.config import load_config
from qtsd.errors import QtsdError
from qtsd.service.daemon import Daemon, Options
from qtsd.scenario import DEFAULT_SCENARIO


class Watched:
    """The simulated DAQ, with what was asked of it written down."""

    def __init__(self, driver):
        self._driver, self.calls = driver, []

    def open(self):
        self.calls.append("open")
        return self._driver.open()

    def write_outputs_v(self, volts):
        self.calls.append("write")
        return self._driver.write_outputs_v(volts)

    def __getattr__(self, name):
        return getattr(self._driver, name)


def _daemon(tmp_path, log: str, log_dir: str | None = None):
    config = load_config(None)
    holder: dict = {}
    driver = Watched(make_driver(config, DEFAULT_SCENARIO, lambda: holder["daemon"].plant_time_s()))
    options = Options(speed=10.0, log_path=log and str(tmp_path / log), log_dir=log_dir,
                      socket_path=str(tmp_path / "ctl.sock"))
    journal = open(tmp_path / f"journal-{log or 'dir'}.jsonl", "w")
    from qtsd.service.journal import configure

    daemon = holder["daemon"] = Daemon(config, driver, options, configure(journal), {"mode": "test"})
    return daemon, driver, journal


@pytest.mark.parametrize("log, log_dir", [("second.mcap", None), (None, "second-logs")])
def test_a_start_refused_for_a_busy_socket_touches_neither_the_daq_nor_the_log(tmp_path, log, log_dir):
    first, _, first_journal = _daemon(tmp_path, "first.mcap")
    try:
        first.start()
        second, driver, journal = _daemon(tmp_path, log, log_dir and str(tmp_path / log_dir))
        try:
            with pytest.raises(QtsdError, match="another qtsd is already serving it"):
                second.start()
        finally:
            second.shutdown()
            journal.close()
        assert driver.calls == []
        assert not (tmp_path / "second.mcap").exists() and not (tmp_path / "second-logs").exists()
        assert (tmp_path / "ctl.sock").exists()  # the refused start left the first one's socket alone
    finally:
        first.shutdown()
        first_journal.close()
    assert not (tmp_path / "ctl.sock").exists()
