"""A dry run's real runner, driven cycle by cycle with the operator's requests between cycles, as the daemon does.

The real runner, control cycle, controller, safety layer and simulated plant on a virtual clock; a request
goes to Operator.handle between two cycles (after the controller's work between cycles), where the daemon
serves its control socket. The plant is the paper's Table II experiment (config/scenarios/paper-table2.toml:
plant gammas 0.40/0.35, 0.5 mm noise). The log is one file (Recorder), or with ``rotate_s`` a run directory
of files rotated every that many seconds of plant time by the daemon's own RotatingRecorder (committed every
cycle, as the daemon commits; no compaction child).
"""

from __future__ import annotations

import time
import tomllib
from pathlib import Path

from drivers import make_driver
from qtsd.config import RecorderSection, parse_config
from qtsd.control import build_controller
from qtsd.recording.reader import read_run
from qtsd.recording.rotation import RotatingRecorder
from qtsd.recording.writer import Recorder
from qtsd.runtime.clock import VirtualClock
from qtsd.runtime.metadata import run_metadata
from qtsd.runtime.runner import dry_runner
from qtsd.scenario import parse_scenario

ROOT = Path(__file__).resolve().parents[2]
with open(ROOT / "config" / "scenarios" / "paper-table2.toml", "rb") as f:
    TABLE_II = parse_scenario(tomllib.load(f))


class Loop:
    """A dry run's runner, one cycle at a time, with requests between cycles; its log on disk at ``path`` (a
    file, or with ``rotate_s`` a directory holding the run's directory of rotated files)."""

    def __init__(self, path, model: dict, controller: dict | None = None, rotate_s: float | None = None):
        self.config = parse_config({"model": model, **({"controller": controller} if controller else {})})
        self.clock = VirtualClock(self.config.controller.period_s)
        self.driver = make_driver(self.config, TABLE_II, self.clock, kind="sim")
        self.driver.open()
        self.path = path
        metadata = run_metadata(self.config, self.config.controller.kind, scenario=TABLE_II)
        if rotate_s is None:
            self.recorder = Recorder(path, time.time_ns(), metadata)
        else:
            section = RecorderSection(directory=str(path), rotate_interval_s=rotate_s, compact=False, fsync=False)
            self.recorder = RotatingRecorder(path, section, time.time_ns(), metadata)
        self.runner = dry_runner(self.config, self.driver, build_controller(self.config), self.clock, self.recorder,
                                 TABLE_II)
        if rotate_s is not None:
            self.runner.commit_every = 1  # as the daemon: each cycle committed, each rotation at its time
        self.runner.emit("start", "test", 0.0)
        self.records: list[dict] = []

    def until(self, t_s: float) -> None:
        r = self.runner
        while r.k * self.config.controller.period_s <= t_s:
            r.one_cycle(self.clock.begin(r.k))
            self.records.append(r.last_record)
            r.k += 1

    def ask(self, action: str) -> dict:
        return self.runner.operator.handle({"cmd": "model", "action": action})

    def close(self):
        self.recorder.close()
        self.driver.close()
        return read_run(self.path)

    def files(self) -> list[Path]:
        """The rotated run's files, in time order."""
        return sorted(Path(self.path).glob("run-*/qtsd-*.mcap"))


# The operator's model commands of rotated_adapting_run, at these plant times (s)
ROTATED_COMMANDS = ((440.0, "revert"), (700.0, "resume"), (1000.0, "freeze"))


def rotated_adapting_run(directory) -> Loop:
    """Table II with ``model.adaptation = "adopt"`` to 1400 s, its files rotated every 200 s (each new file's
    first cycle at 204, 404, ... s): the first fit adopts at 304 s; the operator reverts at 440 s (frozen
    with adopt), resumes at 700 s (the next fit adopts at 744 s, the adaptation period after the revert
    passed), freezes at 1000 s. Closed, its log read back: ``loop.run``."""
    loop = Loop(directory, {"adaptation": "adopt"}, rotate_s=200.0)
    for t_s, action in ROTATED_COMMANDS:
        loop.until(t_s)
        reply = loop.ask(action)
        assert reply["ok"], reply
    loop.until(1400.0)
    loop.run = loop.close()
    return loop
