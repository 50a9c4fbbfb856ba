"""What model.adaptation costs a cycle: prints median and p99 of a step's sample, a window's fit (with the
outlets, as the controller runs it, and the split alone) and an adoption (the new design, between cycles).

    OPENBLAS_NUM_THREADS=1 .venv/bin/python tests/control/adaptation_bench.py

The samples and fits are those of a dry run of config/scenarios/second-mismatch.toml with adopt (every
sample, every fit it makes); the adoption is the controller's own, repeated, alternating between the
plant's parameters and the configured ones, on a controller built as the run builds it.
"""

from __future__ import annotations

import os
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from qtsd.config import parse_config
from qtsd.control import adaptation
from qtsd.control.adaptation import Advice, SplitEstimator
from qtsd.control.controller import OffsetFreeMpc
from qtsd.scenario import load_scenario
from qtsd.sim.dry_run import run_scenario

SCENARIO = Path(__file__).resolve().parents[2] / "config" / "scenarios" / "second-mismatch.toml"


def _figures(name: str, seconds: list[float]) -> str:
    us = np.array(seconds) * 1e6
    return f"{name:<44} {statistics.median(us):9.1f} us  p99 {np.percentile(us, 99):9.1f} us  (n={len(us)})"


def _timed(owner, attribute: str, into: list[float]):
    """Wrap owner.attribute so each call's wall time lands in ``into``."""
    inner = getattr(owner, attribute)

    def wrapper(self, *args, **kwargs):
        started = time.perf_counter()
        try:
            return inner(self, *args, **kwargs)
        finally:
            into.append(time.perf_counter() - started)

    setattr(owner, attribute, wrapper)
    return inner


def main() -> None:
    samples: list[float] = []
    fits: list[float] = []
    originals = {a: _timed(SplitEstimator, a, into) for a, into in (("sample", samples), ("fit", fits))}
    config = parse_config({"model": {"adaptation": "adopt"}})
    with tempfile.TemporaryDirectory() as tmp:
        run_scenario(load_scenario(SCENARIO), config, log_path=Path(tmp) / "run.mcap")
    for attribute, inner in originals.items():
        setattr(SplitEstimator, attribute, inner)
    # the split alone on the same windows: refit each window the run fitted
    split_only: list[float] = []
    est = SplitEstimator(config.model.tanks(), config.controller.period_s)
    rng = np.random.default_rng(0)
    for k in range(est.window + 200):
        est.sample(4.0 * k, 0.1 + rng.normal(0, 5e-4, 4), (8e-6 + 2e-6 * rng.random(), 8e-6 + 2e-6 * rng.random()))
        if len(est._samples) == est.window:
            started = time.perf_counter()
            est.fit()
            split_only.append(time.perf_counter() - started)
    # adoptions: the controller's own, both ways, 200 times
    controller = OffsetFreeMpc(config)
    tanks = config.model.tanks()
    to_plant = Advice("adopt", "", 0.33, 0.42, 0.01, 0.01, (6.6e-6, 6.1e-6), (1e-7, 1e-7))
    to_model = Advice("adopt", "", tanks.gamma_a, tanks.gamma_b, 0.01, 0.01,
                      (tanks.outlet_areas_m2[1], tanks.outlet_areas_m2[3]), (1e-7, 1e-7))
    adoptions: list[float] = []
    for k in range(200):
        controller._owed_adoption = to_plant if k % 2 == 0 else to_model
        started = time.perf_counter()
        assert controller._adopt_owed()
        adoptions.append(time.perf_counter() - started)
    print(f"model.adaptation's costs, {os.uname().nodename}, load average {os.getloadavg()[0]:.1f}, "
          f"OPENBLAS_NUM_THREADS={os.environ.get('OPENBLAS_NUM_THREADS', 'unset')}")
    print(_figures("a step's sample (every cycle)", samples))
    print(_figures(f"a window's fit with the outlets (every {adaptation.FIT_EVERY_S:g} s)", fits))
    print(_figures("a window's fit, the split alone", split_only))
    print(_figures("an adoption (the new design)", adoptions))


if __name__ == "__main__":
    main()
