"""Dry run of an identification experiment: the daemon's manual mode on a virtual clock.

The experiment runs as `qtsd ctl experiment` runs it on the daemon: the
operator steps the pumps through the plan's flows, and every cycle goes
through the control cycle and its safety layer, so an experiment that would
overfill a tank trips here exactly as it would on the rig. The log follows the
standard contract (mode "manual"; its metadata names the controller that ran
beside the experiment, as the daemon's does, so ``qtsd replay`` checks it) and
says in its metadata which experiment it holds, so ``qtsd identify`` needs no
flag for it.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

from drivers import make_driver

from qtsd.config import Config
from qtsd.control import build_controller
from qtsd.recording.writer import Recorder
from qtsd.runtime.clock import VirtualClock
from qtsd.runtime.metadata import run_metadata
from qtsd.runtime.runner import dry_runner
from qtsd.scenario import Scenario
from qtsd.runtime.commands import Experiment
from qtsd.identify.experiments import Plan, plan


@dataclass
class Rehearsal:
    """What a rehearsal of an experiment did: its plan, cycles and the true levels at the end."""

    plan: Plan
    cycles: int
    final_levels_m: tuple[float, float, float, float]  # the true plant at the end


def rehearse(kind: str, log_path, scenario: Scenario, config: Config, period_s: float | None = None) -> Rehearsal:
    """Dry run of experiment ``kind`` on the plant of ``scenario``, logged to ``log_path``."""
    return run_plan(plan(kind, scenario, config, period_s), log_path, config)


def experiment_of(p: Plan) -> Experiment:
    """The plan as the daemon's `qtsd ctl experiment` takes it: flows, and how long each is held."""
    ends = [ph.start_s for ph in p.phases[1:]] + [p.scenario.duration_s]
    return Experiment(p.experiment.kind, tuple((tuple(ph.flows_m3s), end - ph.start_s)
                                               for ph, end in zip(p.phases, ends)))


def run_plan(p: Plan, log_path, config: Config) -> Rehearsal:
    """Dry run of a plan (also one changed by hand, e.g. to rehearse a mistake)."""
    kind = p.experiment.kind
    config = config.model_copy(update={"controller": config.controller.model_copy(update={"period_s": p.period_s})})
    clock = VirtualClock(p.period_s)
    driver = make_driver(config, p.scenario, clock, kind="sim")
    metadata = run_metadata(config, config.controller.kind, scenario=p.scenario, experiment={
        "kind": kind, "period_s": p.period_s, "phases": [[ph.start_s, list(ph.flows_m3s)] for ph in p.phases]})
    n_cycles = int(math.floor(p.scenario.duration_s / p.period_s + 1e-9)) + 1
    sp = p.scenario.setpoint[0]
    with Recorder(log_path, time.time_ns(), metadata) as recorder:
        driver.open()
        try:
            runner = dry_runner(config, driver, build_controller(config), clock, recorder, p.scenario,
                                setpoint_m=(sp.h2_m, sp.h4_m))
            runner.emit("start", f"identification dry run: {kind} ({p.experiment.setup})", 0.0)
            runner.operator.start_experiment(experiment_of(p))
            runner.run(n_cycles)
            runner.operator.end_experiment("complete", runner.t_s)  # when the last step outlasts the run
            runner.emit("stop", "end of experiment", runner.t_s)
        finally:
            driver.close()
    return Rehearsal(p, n_cycles, tuple(driver.plant.levels_m))
