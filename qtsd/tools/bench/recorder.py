"""`qtsd bench --recorder`: figures, not assertions. Recording cost, log size per day, replay speed.

The cycle records are those of a real dry run of the paper's scenario, with
the fields the daemon adds (alarms, trips, timing), repeated on a running
clock. The daemon's mode is measured as the daemon will use it: write the
cycle, then commit, every cycle, through RotatingRecorder.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import numpy as np

from qtsd import __version__
from qtsd.config import RecorderSection, load_config
from qtsd.recording.reader import read_run
from qtsd.recording.writer import Recorder
from qtsd.tools.replay import replay
from qtsd.recording.rotation import RotatingRecorder
from qtsd.scenario import DEFAULT_SCENARIO
from qtsd.runtime.runner import DRY_RUN_COMMIT_CYCLES
from qtsd.sim.dry_run import run_scenario

DAY_S = 86400.0


def _stats(seconds) -> str:
    a = np.asarray(seconds) * 1e6
    return f"median {np.median(a):7.1f} us   p99 {np.percentile(a, 99):7.1f} us"


def _daemon_cycles(run, n: int, period_s: float) -> list[dict]:
    """n cycle records as the daemon will write them, from the dry run's, on a running clock."""
    out = []
    for k in range(n):
        c = dict(run.cycles[k % len(run.cycles)])
        c.update(t_s=k * period_s, alarms=[], trips=[], start_error_s=0.00031, cycle_s=0.0042,
                 overrun=False, read_s=0.0012, write_s=0.00021)
        out.append(c)
    return out


def _record_daemon(directory: Path, cycles: list[dict], settings: RecorderSection, metadata):
    """Per-cycle times of write + commit (cycles that rotated apart), and the bytes left on disk."""
    rec = RotatingRecorder(directory, settings, time.time_ns(), metadata)
    per_cycle, rotations = [], []
    for c in cycles:
        files = len(rec.files)
        started = time.perf_counter()
        rec.write("/qtsd/cycle", c["t_s"], c)
        rec.commit()
        (per_cycle if len(rec.files) == files else rotations).append(time.perf_counter() - started)
    rec.close()
    if rec.fault:
        raise RuntimeError(rec.fault)
    return per_cycle, rotations, sum(f.stat().st_size for f in rec.files)


def _record_dry_run(path: Path, run, metadata) -> list[float]:
    per_cycle = []
    with Recorder(path, time.time_ns(), metadata) as rec:
        for k, (c, p) in enumerate(zip(run.cycles, run.plant)):
            started = time.perf_counter()
            rec.write("/qtsd/cycle", c["t_s"], c)
            rec.write("/qtsd/sim/plant", p["t_s"], p)
            if (k + 1) % DRY_RUN_COMMIT_CYCLES == 0:
                rec.commit()
            per_cycle.append(time.perf_counter() - started)
    return per_cycle


def run_recorder_bench(config_path, cycles: int) -> None:
    config = load_config(config_path)
    period = config.controller.period_s
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        source = tmp / "dry-run.mcap"
        run_scenario(DEFAULT_SCENARIO, config, None, source)
        run = read_run(source)
        metadata = dict(run.metadata, version=__version__)
        records = _daemon_cycles(run, cycles, period)
        print(f"qtsd bench --recorder: {cycles} daemon cycle records from a dry run of the paper's scenario, "
              f"period {period:g} s")
        open_size = packed_size = 0
        for fsync, compact in ((False, False), (True, True)):
            settings = RecorderSection(directory=str(tmp), fsync=fsync, compact=compact)
            per_cycle, rotations, size = _record_daemon(tmp / f"daemon-{fsync}", records, settings, metadata)
            print(f"daemon recording, write + commit every cycle, fsync {'on ' if fsync else 'off'}: "
                  f"{_stats(per_cycle)}; the {len(rotations)} cycles that rotated "
                  f"{'and started a compaction ' if compact else ''}took at most {max(rotations, default=0)*1e3:.1f} ms")
            open_size, packed_size = (size, packed_size) if not compact else (open_size, size)
        interval = config.recorder.rotate_interval_s
        per_day = ((DAY_S - interval) * packed_size + interval * open_size) / cycles / period
        print(f"log size: {open_size / cycles:.0f} B per cycle in the file being written (a chunk per cycle), "
              f"{packed_size / cycles:.0f} B once closed and compacted")
        print(f"  -> {per_day / 1e6:.1f} MB per day of operation at {period:g} s with {interval:g} s files "
              f"(target below 20 MB; {open_size / cycles * DAY_S / period / 1e6:.1f} MB without compaction)")
        dry = _record_dry_run(tmp / "dry.mcap", run, metadata)
        print(f"dry-run recording (cycle + plant, commit every {DRY_RUN_COMMIT_CYCLES} cycles): {_stats(dry)}, "
              f"{(tmp / 'dry.mcap').stat().st_size / len(run.cycles):.0f} B per cycle")
        speeds = []
        for _ in range(3):
            speeds.append(replay(read_run(source)).cycles_per_s)
        print(f"replay ({len(run.cycles)} cycles, read + controller): median {np.median(speeds):,.0f} cycles/s, "
              f"{np.median(speeds) * period:,.0f}x real time")
