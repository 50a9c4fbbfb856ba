"""`qtsd bench`'s dry-run figures: the simulated plant a period, a short run's fixed cost, a 6 h run logged.

- the simulated plant: one 4 s period of the simulated DAQ as the runner meets it (advance the clock,
  read the four inputs, the truth for the log, write the two outputs), on the Table II plant at its
  operating point; and eq. (1)'s integration alone;
- a short run's fixed cost: run_scenario of a one-cycle run with a log (design, solver set-up, recorder
  open and close), in a process that has run one before (imports paid), as a campaign's worker does;
- the dry run of a 6 h scenario (Table II's setpoints, the last held) with full logging.
Figures only; nothing is asserted.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from drivers import make_driver
from qtsd.plant.physics import flows_for_setpoint, integrate
from qtsd.plant.signals import volts_for_flow
from qtsd.runtime.clock import VirtualClock
from qtsd.scenario import DEFAULT_SCENARIO
from qtsd.sim.dry_run import run_scenario

SIX_HOURS_S = 6 * 3600.0


def _stats_us(seconds) -> str:
    a = np.asarray(seconds) * 1e6
    return f"median {np.median(a):8.1f} us   p99 {np.percentile(a, 99):8.1f} us"


def _plant_periods(config, periods: int) -> tuple[list, list]:
    """Per period: (the simulated DAQ's read, truth and write; eq. (1)'s integration alone)."""
    sc = DEFAULT_SCENARIO
    period = config.controller.period_s
    clock = VirtualClock(period)
    driver = make_driver(config, sc, clock, kind="sim")
    truth = driver.plant.params
    flows, levels = flows_for_setpoint(0.0935, 0.0675, truth)  # Table II's first setpoint
    volts = volts_for_flow(flows, config.pumps)
    driver.open()
    daq, alone = [], []
    for k in range(1, periods + 1):
        clock.t_s = k * period
        started = time.perf_counter()
        driver.read_channels_v()
        driver.plant_truth()
        driver.write_outputs_v(volts)
        daq.append(time.perf_counter() - started)
        h = tuple(levels)
        started = time.perf_counter()
        integrate(h, tuple(flows), truth, period)
        alone.append(time.perf_counter() - started)
    driver.close()
    return daq, alone


def _short_runs(config, runs: int) -> list:
    sc = DEFAULT_SCENARIO.model_copy(update={"duration_s": config.controller.period_s,
                                             "setpoint": DEFAULT_SCENARIO.setpoint[:1]})
    walls = []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(runs + 1):
            started = time.perf_counter()
            run_scenario(sc, config, "mpc", Path(tmp) / f"short-{i}.mcap")
            walls.append(time.perf_counter() - started)
    return walls[1:]  # the first paid the imports and first calls


def print_dry_run_figures(config) -> None:
    daq, alone = _plant_periods(config, 3000)
    print(f"simulated plant a {config.controller.period_s:g} s period (read, truth, write; 3000 periods): "
          f"{_stats_us(daq)}")
    print(f"  eq. (1)'s integration alone, at Table II's operating point:     {_stats_us(alone)}")
    walls = _short_runs(config, 20)
    print(f"a short run's fixed cost (one-cycle dry run with a log: design, QP set-up, recorder; 20 runs): "
          f"median {np.median(walls) * 1e3:.1f} ms   p99 {np.percentile(walls, 99) * 1e3:.1f} ms")
    six_hours = DEFAULT_SCENARIO.model_copy(update={"duration_s": SIX_HOURS_S})
    speeds = []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(3):
            speeds.append(run_scenario(six_hours, config, "mpc", Path(tmp) / f"six-{i}.mcap").speed)
    print(f"dry run with logging, 6 h scenario (Table II's setpoints, the last held; 3 runs): "
          f"median {np.median(speeds):,.0f}x real time, fastest {max(speeds):,.0f}x")
