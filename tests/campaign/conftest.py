"""Small campaigns for the tests: a 300 s Table II scenario (75 cycles, a fraction of a second per run)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from helpers.fuzz_toml import run_cli

ROOT = Path(__file__).resolve().parents[2]

SHORT_SCENARIO = """\
duration_s = 300.0
seed = 1
[plant]
gamma_a = 0.40
gamma_b = 0.35
initial_levels_m = [0.06, 0.05, 0.05, 0.04]
sensor_noise_std_m = 0.0005
[[setpoint]]
at_s = 0.0
h2_m = 0.0935
h4_m = 0.0675
[[setpoint]]
at_s = 150.0
h2_m = 0.110
h4_m = 0.080
[[event]]
kind = "leak"
at_s = 220.0
tank = 4
area_m2 = 1e-6
"""

# 2 x 2 grid points x 2 draws: gamma_a = 0.7 with gamma_b = 0.35 flips the gain sign (1 - 0.7 - 0.35 < 0).
GRID_SPEC = """\
scenario = "short.toml"
samples = 2
seed = 7
[grid]
"plant.gamma_a" = [0.3, 0.7]
"controller.horizon" = [20, 30]
[random]
"plant.sensor_noise_std_m" = { normal = [5e-4, 1e-4], min = 0.0 }
"event.leak.area_m2" = { uniform = [0.0, 2e-6] }
"""


def write_spec(folder: Path, text: str = GRID_SPEC, name: str = "spec.toml") -> Path:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "short.toml").write_text(SHORT_SCENARIO)
    (folder / name).write_text(text)
    return folder / name


def cli_env() -> dict:
    """The environment of a qtsd or dask child: this checkout importable, no thread pools in BLAS."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), *filter(None, [env.get("PYTHONPATH")])])
    return env


def table(out: Path, drop=("wall_s",)) -> list[dict]:
    """results.parquet as a list of rows, without the columns that are wall-clock times."""
    import pyarrow.parquet as pq

    t = pq.read_table(out / "results.parquet").to_pylist()
    return [{k: v for k, v in row.items() if k not in drop} for row in t]


def lines(out: Path) -> list[dict]:
    return [json.loads(x) for x in (out / "results.jsonl").read_text().splitlines()]


@pytest.fixture(scope="session")
def local_campaign(tmp_path_factory):
    """The grid spec run once on the embedded LocalCluster of 2 workers, through the command line."""
    folder = tmp_path_factory.mktemp("local")
    spec = write_spec(folder)
    out = folder / "out"
    status, stdout, stderr, escaped = run_cli(["campaign", str(spec), "--out", str(out), "--workers", "2"])
    assert status == 0 and escaped is None, (stderr, escaped)
    return spec, out, subprocess.CompletedProcess([], status, stdout, stderr)


class DaskProcesses:
    """A real `dask scheduler` and `dask worker` processes on loopback, started and killed by the test."""

    def __init__(self, folder: Path, workers: int = 2):
        self.folder = folder
        self.file = folder / "scheduler.json"
        dask = [sys.executable, "-m", "distributed.cli.dask_scheduler"]
        self.scheduler = subprocess.Popen(dask + ["--host", "127.0.0.1", "--port", "0", "--no-dashboard",
                                                  "--scheduler-file", str(self.file)],
                                          env=cli_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        self._wait(lambda: self.file.exists() and self.file.stat().st_size > 0, "the scheduler file")
        self.address = json.loads(self.file.read_text())["address"]
        self.workers = [self.add_worker(f"w{i}") for i in range(workers)]
        from distributed import Client

        with Client(self.address, timeout="30s") as client:
            client.wait_for_workers(workers, timeout=120)

    def add_worker(self, name: str) -> subprocess.Popen:
        # --no-nanny: the worker is this very process, so killing it kills the worker (no nanny restarts it)
        return subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_worker", self.address, "--nthreads", "1",
                                 "--no-nanny", "--host", "127.0.0.1", "--no-dashboard", "--name", name],
                                env=cli_env(), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)

    @staticmethod
    def _wait(ready, what, timeout_s=60.0):
        import time

        deadline = time.monotonic() + timeout_s
        while not ready():
            if time.monotonic() > deadline:
                raise AssertionError(f"{what} did not appear in {timeout_s} s")
            time.sleep(0.05)

    def stop(self):
        for p in [*self.workers, self.scheduler]:
            if p.poll() is None:
                p.kill()
            p.wait(timeout=30)


@pytest.fixture(scope="module")
def dask_processes(tmp_path_factory):
    procs = DaskProcesses(tmp_path_factory.mktemp("dask"))
    yield procs
    procs.stop()
