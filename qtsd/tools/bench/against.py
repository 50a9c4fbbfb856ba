"""`qtsd bench --against REV`: this tree's controller step, dry run and recorder against another revision's.

Figures taken on one shared machine move with its load, so a comparison
made an hour apart says little. Here both trees are measured in the same
run, in alternating rounds (old, new, old, new, ...), each round in a fresh
interpreter, and the ratios new/old are printed. The other revision is
taken from git (``git archive``), so this runs from a source checkout.

What each round measures, on the paper's Table II scenario:
- the controller step (observer + target + QP) in a closed loop on eq. (1);
- the dry-run speed with recording off, the controller's design included (each run designs it as a fresh
  process does: the Riccati solutions a tree keeps per process are dropped before each run);
- the recorder's cost per cycle: the same dry run with a log, minus without;
- the Python function calls each of these makes (cProfile): on a loaded machine
  the times scatter by tens of per cent, the call counts not at all.
Once per tree, after the rounds: the daemon itself with the hardware driver loaded (``qtsd run`` with
the tree's config/lab-adam.toml, the ADAM driver, against the tree's own ``qtsd plant --pty``, both at
``--speed 100`` with ``--hil-dry-run``; ``--log-dir``, as the service records), its resident memory once
it serves its socket and at its last cycle, and its log a day: the run's files once closed and
compacted, scaled to the 21,600 cycles of a day at 4 s. (On the simulated driver today's daemon also
logs the plant's truth, which 0.1.0's did not and a real plant has not.)
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tarfile
import tempfile
import time
from io import BytesIO
from pathlib import Path

import numpy as np
from mcap.reader import make_reader

from qtsd import ONE_BLAS_THREAD
from qtsd.errors import QtsdError

# Runs inside each tree's interpreter: the module names moved in the layout of issue 11, so both are tried.
_ROUND = r"""
import json, sys, tempfile, time
from pathlib import Path
import numpy as np
try:
    from qtsd.sim.dry_run import run_scenario
    from qtsd.scenario import DEFAULT_SCENARIO
    from qtsd.plant.physics import integrate
except ImportError:
    from qtsd.simulate import run_scenario
    from qtsd.scenario import DEFAULT_SCENARIO
    from qtsd.physics import integrate
from qtsd.config import parse_config
from qtsd.control import OffsetFreeMpc
try:  # the Riccati solutions a tree keeps per process (qtsd.control.riccati, since 2026-12-21): dropped before
    # each dry run, so that every run designs its controller as a fresh `qtsd dry-run` process does
    from qtsd.control.riccati import _kept as _kept_riccati
    fresh_design = _kept_riccati.clear
except ImportError:  # a tree that keeps none
    def fresh_design():
        pass

config = parse_config({})
steps, dry_runs = int(sys.argv[1]), int(sys.argv[2])
sc = DEFAULT_SCENARIO
ctl = OffsetFreeMpc(config)
truth = config.model.tanks().with_changes(gamma_a=sc.plant.gamma_a, gamma_b=sc.plant.gamma_b)
rng = np.random.default_rng(sc.seed)
period = config.controller.period_s
h, step_s = tuple(sc.plant.initial_levels_m), []
for k in range(steps):
    t = (k * period) % sc.duration_s
    if t == 0.0:
        h = tuple(sc.plant.initial_levels_m)
        ctl.reset()
    sp = sc.setpoint_at(t)
    y = np.array(h) + rng.normal(0.0, sc.plant.sensor_noise_std_m, 4)
    started = time.perf_counter()
    r = ctl.step(y, (sp.h2_m, sp.h4_m))
    step_s.append(time.perf_counter() - started)
    h = integrate(h, r.flows_m3s, truth, period)
def whole_run(*log):
    # timed from outside, the same span in both trees: the design, the recorder, the cycles and the
    # summary (the summary's wall_s began after the design in 0.1.0, before it since issue 11)
    fresh_design()
    started = time.perf_counter()
    s = run_scenario(sc, config, "mpc", *log)
    return s, (time.perf_counter() - started) / s.cycles
bare, logged = [], []
with tempfile.TemporaryDirectory() as tmp:
    for i in range(dry_runs):
        s, per_cycle = whole_run()
        bare.append(per_cycle)
        s, per_cycle = whole_run(Path(tmp) / f"r{i}.mcap")
        logged.append(per_cycle)
# Python calls per unit of work: a figure the machine's load cannot move.
import cProfile, pstats
def calls(fn):
    pr = cProfile.Profile()
    pr.enable()
    fn()
    pr.disable()
    return pstats.Stats(pr).total_calls
ctl.reset()
step_calls = calls(lambda: [ctl.step(np.array(sc.plant.initial_levels_m), (0.0935, 0.0675)) for _ in range(200)]) / 200
with tempfile.TemporaryDirectory() as tmp:
    fresh_design()
    bare_calls = calls(lambda: run_scenario(sc, config, "mpc")) / s.cycles
    fresh_design()
    logged_calls = calls(lambda: run_scenario(sc, config, "mpc", Path(tmp) / "c.mcap")) / s.cycles
print(json.dumps({"step_s": step_s, "cycle_bare_s": min(bare), "cycle_logged_s": min(logged),
                  "duration_s": sc.duration_s, "cycles": s.cycles, "step_calls": step_calls,
                  "cycle_bare_calls": bare_calls, "cycle_logged_calls": logged_calls}))
"""


def _extract(rev: str, into: Path) -> Path:
    root = subprocess.run(["git", "rev-parse", "--show-toplevel"], capture_output=True, text=True,
                          cwd=Path(__file__).resolve().parent)
    if root.returncode != 0:
        raise QtsdError("qtsd bench --against: needs a git checkout of qtsd (this qtsd is not in one)")
    archive = subprocess.run(["git", "archive", "--format=tar", rev, "qtsd", "drivers", "config"], capture_output=True,
                             cwd=root.stdout.strip())
    if archive.returncode != 0:
        raise QtsdError(f"qtsd bench --against: git cannot find revision {rev!r}: "
                        f"{archive.stderr.decode(errors='replace').strip().splitlines()[-1:]}")
    with tarfile.open(fileobj=BytesIO(archive.stdout)) as tar:
        tar.extractall(into, filter="data")
    return into


def _tree_env(tree: Path) -> dict:
    """The environment both trees run in: the tree's qtsd first on the path, and the BLAS threads of this
    command (one unless the user set them: qtsd.ONE_BLAS_THREAD), so that the trees differ only by their code.
    0.1.0 set no thread count of its own, so its rounds ran on OpenBLAS's default pool until 2026-12-21."""
    blas = {name: os.environ.get(name, value) for name, value in ONE_BLAS_THREAD.items()}
    return {"PYTHONPATH": str(tree), "PATH": "/usr/bin:/bin", **blas}


def _round(tree: Path, steps: int) -> dict:
    dry_runs = 3 if steps >= 100 else 1  # a short look (a test, a smoke run) takes one dry run each way
    out = subprocess.run([sys.executable, "-c", _ROUND, str(steps), str(dry_runs)], capture_output=True, text=True,
                         env=_tree_env(tree), cwd=tree)
    if out.returncode != 0:
        raise QtsdError(f"qtsd bench --against: a round in {tree} failed: {out.stderr.strip().splitlines()[-1:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


DAEMON_SPEED = 100.0  # a 40 ms wall period: the emulated ADAM modules answer over the pty in time
DAY_CYCLES = 86400 / 4.0


def _resident_mb(pid: int) -> float | None:
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except OSError:
        return None
    line = next((ln for ln in status.splitlines() if ln.startswith("VmRSS:")), None)
    return None if line is None else int(line.split()[1]) / 1024


def _compacted(f: Path) -> bool:
    """Rewritten with large chunks (qtsd.recording.compaction): far fewer chunks than messages, where the
    file being written has one a cycle."""
    try:
        with f.open("rb") as stream:
            statistics = make_reader(stream).get_summary().statistics
        return statistics.chunk_count * 20 <= statistics.message_count
    except Exception:  # noqa: BLE001 - being replaced, or not yet closed: not done
        return False


def _compacted_bytes(logs: Path, wait_s: float = 300.0) -> tuple[int, bool]:
    """The run's bytes once every file is compacted (the daemon waits 30 s for its last compactions and leaves
    them to finish alone), and whether they all were within ``wait_s``."""
    deadline = time.monotonic() + wait_s
    while True:
        files = sorted(logs.rglob("*.mcap"))
        done = bool(files) and not any(logs.rglob("*.compacting")) and all(map(_compacted, files))
        if done or time.monotonic() > deadline:
            return sum(f.stat().st_size for f in files), done
        time.sleep(0.5)


def _hardware_config(tree: Path, link: Path, into: Path) -> Path:
    """The tree's ADAM rig configuration with its port at ``link``, where ``qtsd plant`` serves."""
    lab = (tree / "config" / "lab-adam.toml").read_text().replace('port = "/dev/ttyUSB0"', f'port = "{link}"')
    config = into / "hil.toml"
    config.write_text(lab + "\n[service]\ninitial_setpoint_m = [0.0935, 0.0675]\n")
    return config


def _daemon(tree: Path, cycles: int) -> dict:
    """One `qtsd run` of ``tree`` with the ADAM driver against its `qtsd plant`: resident MB once it serves its
    socket and at its end, and its log's bytes once compacted."""
    with tempfile.TemporaryDirectory(prefix="qtsd-bench-daemon-") as tmp:
        tmp = Path(tmp)
        socket, logs, link = tmp / "control.sock", tmp / "logs", tmp / "ttyQTSD"
        env = _tree_env(tree)
        config = _hardware_config(tree, link, tmp)
        plant = subprocess.Popen([sys.executable, "-m", "qtsd.cli", "plant", "--pty", "--link", str(link), "--config",
                                  str(config), "--speed", f"{DAEMON_SPEED:g}", "--duration-s", "100000000"],
                                 env=env, cwd=tree, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            deadline = time.monotonic() + 60
            while not link.is_symlink():
                if plant.poll() is not None or time.monotonic() > deadline:
                    raise QtsdError(f"qtsd bench --against: `qtsd plant` of {tree} did not open its port")
                time.sleep(0.05)
            serving, last, err, code = _run_daemon(tree, env, config, cycles, socket, logs)
        finally:
            plant.terminate()
            try:
                plant.wait(10)
            except subprocess.TimeoutExpired:  # never leave a plant behind the bench
                plant.kill()
                plant.wait()
        if code != 0 or serving is None:
            raise QtsdError(f"qtsd bench --against: the daemon of {tree} failed: {err.strip().splitlines()[-1:]}")
        log_bytes, compacted = _compacted_bytes(logs)
    return {"start_mb": serving, "end_mb": last, "log_day_mb": log_bytes / cycles * DAY_CYCLES / 1e6,
            "compacted": compacted}


def _run_daemon(tree: Path, env: dict, config: Path, cycles: int, socket: Path, logs: Path):
    """`qtsd run` to its last cycle, its VmRSS sampled every 0.2 s: (once serving, last, stderr, exit code)."""
    # stderr to a file, not a pipe: a pipe read only at the end would stop a daemon that says more than 64 kB
    with tempfile.TemporaryFile("w+") as stderr:
        proc = subprocess.Popen([sys.executable, "-m", "qtsd.cli", "run", str(config), "--hil-dry-run", "--speed",
                                 f"{DAEMON_SPEED:g}", "--cycles", str(cycles), "--log-dir", str(logs), "--socket",
                                 str(socket)], env=env, cwd=tree, stdout=subprocess.DEVNULL, stderr=stderr, text=True)
        serving, last = None, None
        try:
            while proc.poll() is None:
                rss = _resident_mb(proc.pid)
                if rss is not None:
                    last = rss
                    if serving is None and socket.exists():
                        serving = rss
                time.sleep(0.2)
        finally:
            if proc.poll() is None:
                proc.kill()
            proc.wait()
        stderr.seek(0)
        err = stderr.read()
    return serving, last, err, proc.returncode


def run_against_bench(rev: str, rounds: int, steps: int) -> None:
    here = Path(__file__).resolve().parents[3]
    with tempfile.TemporaryDirectory() as tmp:
        old = _extract(rev, Path(tmp) / "old")
        print(f"qtsd bench --against {rev}: {rounds} alternating rounds per tree, {steps} controller steps "
              f"and up to 3+3 dry runs of the paper's scenario in each; new = {here}; both trees with "
              f"OPENBLAS_NUM_THREADS={_tree_env(here)['OPENBLAS_NUM_THREADS']}")
        results = {"old": [], "new": []}
        for i in range(rounds):
            for name, tree in (("old", old), ("new", here)):
                results[name].append(_round(tree, steps))
                print(f"  round {i + 1} {name} done", flush=True)
        daemon_cycles = max(200, 2 * steps)  # 1,000 steps (the most): 2,000 cycles, 80 s of wall time, 2.2 h of plant
        daemons = {}
        for name, tree in (("old", old), ("new", here)):
            daemons[name] = _daemon(tree, daemon_cycles)
            print(f"  daemon {name} done ({daemon_cycles} cycles at --speed {DAEMON_SPEED:g}, the ADAM driver"
                  f"{'' if daemons[name]['compacted'] else '; its files were not all compacted in 300 s'})", flush=True)
    figures = {}
    for name, rs in results.items():
        step = np.concatenate([r["step_s"] for r in rs]) * 1e6
        bare = np.array([r["cycle_bare_s"] for r in rs]) * 1e6
        logged = np.array([r["cycle_logged_s"] for r in rs]) * 1e6
        figures[name] = {
            "step median [us]": np.median(step), "step p99 [us]": np.percentile(step, 99),
            "dry run [x real time]": rs[0]["duration_s"] / (np.median(bare) * 1e-6 * rs[0]["cycles"]),
            "dry-run cycle, no log [us]": np.median(bare),
            "logging cost [us/cycle]": np.median(logged - bare),
            "calls per controller step": rs[0]["step_calls"],
            "calls per dry-run cycle": rs[0]["cycle_bare_calls"],
            "calls per recorded cycle": rs[0]["cycle_logged_calls"] - rs[0]["cycle_bare_calls"],
            "daemon memory, serving [MB]": daemons[name]["start_mb"],
            f"daemon memory, cycle {daemon_cycles} [MB]": daemons[name]["end_mb"],
            "log a day, compacted [MB]": daemons[name]["log_day_mb"],
        }
    print(f"{'figure':30s} {'old':>12s} {'new':>12s} {'new/old':>8s}")
    for key in figures["old"]:
        o, n = figures["old"][key], figures["new"][key]
        print(f"{key:30s} {o:12.1f} {n:12.1f} {n / o if o else float('nan'):8.2f}")
    print("(a ratio below 1 is faster, except the dry-run speed, where above 1 is faster; the Python calls\n"
          " per unit of work, counted by cProfile, do not move with the machine's load as the times do;\n"
          " the logging cost is a logged dry run's cycle less an unlogged one's: since 2026-12-22 a run without a\n"
          " log assembles only the summary's fields of a record, so a tree since then pays the whole record there)")
