"""`qtsd bench --loop`: how well the daemon keeps its period, and what it costs at 4 s.

Runs the real service (`qtsd run` as a subprocess on the simulated plant) and
reads the start-time error of every cycle from its log:
- 10,000 cycles at a 20 ms wall period (the paper's 4 s at speed 200), idle
  and with the other core(s) kept busy by a CPU burner;
- then the 4 s period in real time, for the service's CPU share and resident memory.
Targets (issue 3): p99 start-time error below 2 ms, no cumulative drift,
below 1 % CPU and 150 MB resident at 4 s.
"""

from __future__ import annotations

import json
import multiprocessing
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from mcap.reader import make_reader

from qtsd.service.daemon import MIN_PERIOD_WALL_S


def _burn(stop_at: float) -> None:
    x = 0
    while time.monotonic() < stop_at:
        x += 1


def _run_service(workdir: Path, speed: float, cycles: int, sample_proc: bool = False, realtime: bool = False) -> dict:
    log = workdir / f"bench-{speed:g}-{cycles}-{realtime}.mcap"
    config = workdir / ("rt.toml" if realtime else "normal.toml")
    config.write_text("[service]\nrealtime_priority = 20\n" if realtime else "")
    cmd = [sys.executable, "-m", "qtsd.cli", "run", str(config), "--speed", str(speed), "--cycles", str(cycles),
           "--log", str(log), "--socket", str(workdir / "bench.sock")]
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[3]))
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    samples = []
    if sample_proc:
        tick = os.sysconf("SC_CLK_TCK")
        while proc.poll() is None:
            try:
                fields = Path(f"/proc/{proc.pid}/stat").read_text().rsplit(")", 1)[1].split()
                status = Path(f"/proc/{proc.pid}/status").read_text()
            except OSError:
                break
            cpu_s = (int(fields[11]) + int(fields[12])) / tick
            rss_kb = int(next(ln.split()[1] for ln in status.splitlines() if ln.startswith("VmRSS:")))
            samples.append((time.monotonic(), cpu_s, rss_kb))
            time.sleep(1.0)
    if proc.wait() != 0:
        raise RuntimeError(f"qtsd run exited {proc.returncode}")
    errors, ks = [], []
    with open(log, "rb") as f:
        for _, _channel, message in make_reader(f).iter_messages(topics=["/qtsd/cycle"]):
            m = json.loads(message.data)
            errors.append(m["start_error_s"])
            ks.append(m["cycle"])
    return {"errors_s": np.array(errors), "k": np.array(ks), "samples": samples}


def _realtime_allowed() -> bool:
    try:
        before = os.sched_getscheduler(0), os.sched_getparam(0)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
        os.sched_setscheduler(0, before[0], before[1])
        return True
    except OSError:
        return False


def _timing_line(name: str, r: dict, period_s: float) -> str:
    e = r["errors_s"][1:]  # the first cycle starts at t0 by definition
    # Drift: deadlines are absolute, so a start error must not grow with time; compare
    # the median error of the last tenth of the run with that of the first tenth.
    tenth = max(1, len(e) // 10)
    drift_s = float(np.median(e[-tenth:]) - np.median(e[:tenth]))
    span_s = (r["k"][-1] - r["k"][1]) * period_s
    return (f"  {name:<7} {len(e):6d} cycles  start error median {np.median(e) * 1e3:6.3f} ms  "
            f"p99 {np.percentile(e, 99) * 1e3:6.3f} ms  worst {e.max() * 1e3:7.3f} ms  "
            f"drift {drift_s * 1e3:+.3f} ms over {span_s:.0f} s")


def run_loop_bench(cycles: int = 10000, service_s: float = 60.0) -> None:
    period_wall_s = 0.02
    speed = 4.0 / period_wall_s
    print(f"qtsd bench --loop: `qtsd run` on the simulated plant, 4 s period at speed {speed:g} "
          f"= {period_wall_s * 1e3:g} ms wall period, {os.cpu_count()} CPU(s)")
    with tempfile.TemporaryDirectory() as tmp:
        work = Path(tmp)
        idle = _run_service(work, speed, cycles)
        print(_timing_line("idle", idle, period_wall_s))
        # the shortest wall period `qtsd run --speed` accepts (loop.MIN_PERIOD_WALL_S): does the loop keep it?
        shortest = _run_service(work, 4.0 / MIN_PERIOD_WALL_S, cycles)
        skipped = int(shortest["k"][-1] + 1 - len(shortest["k"]))
        print(_timing_line(f"{MIN_PERIOD_WALL_S * 1e3:g} ms", shortest, MIN_PERIOD_WALL_S)
              + f"  {skipped} deadline(s) skipped: the shortest period --speed accepts")
        burners = max(1, (os.cpu_count() or 2) - 1)
        stop_at = time.monotonic() + 2 * cycles * period_wall_s + 60
        procs = [multiprocessing.Process(target=_burn, args=(stop_at,)) for _ in range(burners)]
        for p in procs:
            p.start()
        try:
            loaded = _run_service(work, speed, cycles)
            print(_timing_line("loaded", loaded, period_wall_s) + f"  ({burners} busy process(es))")
            if _realtime_allowed():
                fifo = _run_service(work, speed, cycles, realtime=True)
                print(_timing_line("loaded", fifo, period_wall_s) + "  SCHED_FIFO 20 (as the unit file runs it)")
            else:
                print("  (SCHED_FIFO not permitted here: run as root for the figure the unit file gives)")
        finally:
            for p in procs:
                p.terminate()
                p.join()
        n = max(3, int(service_s / 4.0))
        real = _run_service(work, 1.0, n, sample_proc=True)
        s = real["samples"]
        steady = [x for x in s if x[0] - s[0][0] >= 8.0] or s  # after start-up (imports, QP set-up)
        cpu = (steady[-1][1] - steady[0][1]) / max(steady[-1][0] - steady[0][0], 1e-9)
        rss_mb = max(x[2] for x in s) / 1024.0
        print(f"  4 s period, real time, {n} cycles: CPU {cpu * 100:.3f} % of one core (after start-up), "
              f"resident memory peak {rss_mb:.1f} MB")
        print(_timing_line("4 s", real, 4.0))
