"""`qtsd bench`: figures, not assertions. Controller step, the same QP in OSQP, dry-run speed."""

from __future__ import annotations

import os
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from qtsd.config import load_config
from qtsd.control import OffsetFreeMpc
from qtsd.plant.physics import integrate
from qtsd.scenario import DEFAULT_SCENARIO
from qtsd.sim.dry_run import run_scenario
from qtsd.tools.bench.dry_run import print_dry_run_figures


def _stats(seconds) -> str:
    a = np.asarray(seconds) * 1e6
    return f"median {np.median(a):8.1f} us   p99 {np.percentile(a, 99):8.1f} us   max {a.max():8.1f} us"


@dataclass
class StepTimes:
    """Per step: wall time, this thread's CPU time (what preemption on a loaded machine does not add),
    the path the QP took, PIQP's iterations and solves."""
    wall_s: list = field(default_factory=list)
    cpu_s: list = field(default_factory=list)
    statuses: list = field(default_factory=list)
    iterations: list = field(default_factory=list)
    piqp_solves: list = field(default_factory=list)
    guesses: list = field(default_factory=list)
    dual_steps: list = field(default_factory=list)
    kept_maps: list = field(default_factory=list)
    shifted_maps: list = field(default_factory=list)

    def add(self, wall_s: float, cpu_s: float, result, qp) -> None:
        self.wall_s.append(wall_s)
        self.cpu_s.append(cpu_s)
        self.statuses.append(result.qp_status)
        self.iterations.append(result.qp_iterations)
        self.piqp_solves.append(qp.last.piqp_solves)
        self.guesses.append(qp.last.guesses)
        self.dual_steps.append(qp.last.dual_steps)
        self.kept_maps.append(qp.last.kept_map and not qp.last.shifted_map)
        self.shifted_maps.append(qp.last.shifted_map)


def _timed_step(ctl, times: StepTimes, *args):
    wall, cpu = time.perf_counter(), time.thread_time()
    r = ctl.step(*args)
    cpu, wall = time.thread_time() - cpu, time.perf_counter() - wall
    times.add(wall, cpu, r, ctl.qp)
    return r


def _closed_loop_problems(config, cycles: int):
    """Time controller steps on the paper's scenario (nonlinear plant, noise) and keep each QP's data."""
    ctl = OffsetFreeMpc(config)
    sc = DEFAULT_SCENARIO
    truth = config.model.tanks().with_changes(gamma_a=sc.plant.gamma_a, gamma_b=sc.plant.gamma_b)
    rng = np.random.default_rng(sc.seed)
    period = config.controller.period_s
    h, times, problems = tuple(sc.plant.initial_levels_m), StepTimes(), []
    for k in range(cycles):
        t = (k * period) % sc.duration_s
        if t == 0.0:  # restart the scenario so the sample holds transients as well as steady tracking
            h = tuple(sc.plant.initial_levels_m)
            ctl.reset()
        sp = sc.setpoint_at(t)
        y = np.array(h) + rng.normal(0.0, sc.plant.sensor_noise_std_m, 4)
        r = _timed_step(ctl, times, y, (sp.h2_m, sp.h4_m))
        problems.append(ctl.qp.problem())  # the QP this step solved, kept to solve it again in PIQP alone
        ctl.between_cycles()  # as the runner does, after the write: a re-linearisation is not the step's
        h = integrate(h, r.flows_m3s, truth, period)
    return ctl, times, problems


def _time_piqp(ctl, problems):
    """The full QP (every level-limit row) in PIQP alone, update and solve: what every constrained step cost
    before the exact paths of mpc.py."""
    out = []
    for problem in problems:
        started = time.perf_counter()
        ctl.qp.solve_full(problem)
        out.append(time.perf_counter() - started)
    return out


MIN_ROUNDS = 5  # runs of the same (deterministic) steps for each step's least time


def _least(times: StepTimes, again: list) -> np.ndarray:
    """Each step's least wall time over the runs: the same steps (checked: the same paths), so a
    preemption on a loaded machine, which rarely hits one step in every run, drops out."""
    for other in again:
        assert other.statuses == times.statuses, "the runs' steps differ: not deterministic"
    return np.min(np.vstack([times.wall_s] + [other.wall_s for other in again]), axis=0)


def _print_paths(times: StepTimes) -> None:
    """Each path's step times, and PIQP's work per step: figures the machine's load cannot move."""
    for status in sorted(set(times.statuses)):
        picked = [i for i, s in enumerate(times.statuses) if s == status]
        print(f"  {len(picked):5d} steps {status + ':':15s}        {_stats([times.wall_s[i] for i in picked])}")
    solves, iters = np.array(times.piqp_solves), np.array(times.iterations)
    print(f"  PIQP per step: {solves.mean():.3f} solves ({np.count_nonzero(solves)} of {solves.size} steps call it, "
          f"at most {solves.max()}), {iters.mean():.2f} iterations (at most {iters.max()}); "
          f"active sets tried: {np.mean(times.guesses):.2f} a step, at most {max(times.guesses)}")
    dual = [n for n in times.dual_steps if n]
    print(f"  dual active-set method (the guesses went round): {len(dual)} steps need it, "
          f"{sum(dual)} of its steps in all, at most {max(dual, default=0)} in one")
    print(f"  the last active set's map, kept between cycles, certified: {sum(times.kept_maps)} steps; "
          f"that set shifted one cycle on: {sum(times.shifted_maps)} steps")


def _time_osqp(ctl, problems):
    try:
        import osqp
        import scipy.sparse as sp
    except ImportError:
        return None
    qp = ctl.qp
    nz = qp.Hq.shape[0]
    A = sp.vstack([sp.csc_matrix(qp.G), sp.identity(nz, format="csc")], format="csc")
    big = 1e20  # OSQP takes +-inf, but finite sentinels keep it in its documented range
    p = problems[0]
    c, h_l, h_u, x_l, x_u = p.c, p.h_l, p.h_u, p.x_l, p.x_u
    solver = osqp.OSQP()
    solver.setup(P=sp.triu(sp.csc_matrix(qp.Hq), format="csc"), q=c, A=A,
                 l=np.clip(np.concatenate([h_l, x_l]), -big, big), u=np.clip(np.concatenate([h_u, x_u]), -big, big),
                 verbose=False, eps_abs=1e-6, eps_rel=1e-6, polishing=True)
    out, statuses = [], {}
    for p in problems:
        c, h_l, h_u, x_l, x_u = p.c, p.h_l, p.h_u, p.x_l, p.x_u
        started = time.perf_counter()
        solver.update(q=c, l=np.clip(np.concatenate([h_l, x_l]), -big, big),
                      u=np.clip(np.concatenate([h_u, x_u]), -big, big))
        result = solver.solve(raise_error=False)  # a failed solve is counted, not raised
        out.append(time.perf_counter() - started)
        statuses[result.info.status] = statuses.get(result.info.status, 0) + 1
    print(f"  OSQP outcomes: {statuses}")
    return out


def run_bench(config_path, cycles: int) -> None:
    config = load_config(config_path)
    c = config.controller
    print(f"qtsd bench: horizon {c.horizon}, {c.control_horizon} free moves, period {c.period_s:g} s, "
          f"{cycles} steps on the paper's Table II scenario")
    ctl, times, problems = _closed_loop_problems(config, cycles)
    print(f"controller step (observer + target + QP):  {_stats(times.wall_s)}")
    print(f"  the same steps, this thread's CPU time:  {_stats(times.cpu_s)}")
    again = [_closed_loop_problems(config, cycles)[1] for _ in range(MIN_ROUNDS - 1)]
    print(f"  each step's least of {MIN_ROUNDS} runs:           {_stats(_least(times, again))}")
    # Most steps find the QP's solution without PIQP (no limit active, or a certified active set);
    # the ones that need it set the worst case, so each path is printed.
    _print_paths(times)
    piqp_s = _time_piqp(ctl, problems)
    print(f"QP alone, PIQP on the full QP (update + solve, every step's QP): {_stats(piqp_s)}")
    osqp_s = _time_osqp(ctl, problems)
    if osqp_s is None:
        print("QP alone, OSQP: not installed (pip install '.[bench]' in the qtsd clone)")
    else:
        print(f"QP alone, OSQP (update + solve, eps 1e-6): {_stats(osqp_s)}")
        print(f"  OSQP / PIQP time ratio: median {np.median(osqp_s) / np.median(piqp_s):.2f}, "
              f"p99 {np.percentile(osqp_s, 99) / np.percentile(piqp_s, 99):.2f}")
    speeds = []
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(5):
            summary = run_scenario(DEFAULT_SCENARIO, config, "mpc", Path(tmp) / f"bench-{i}.mcap")
            speeds.append(summary.speed)
    print(f"dry run with logging ({DEFAULT_SCENARIO.duration_s:g} s scenario, 5 runs): "
          f"median {np.median(speeds):,.0f}x real time, fastest {max(speeds):,.0f}x, slowest {min(speeds):,.0f}x")
    print_dry_run_figures(config)
    # Timings on a shared machine move with its load; say what it was.
    load_1min = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"conditions: load average {load_1min:.2f} over the last minute, {os.cpu_count()} CPUs")


def _time_driver(driver, cycles: int):
    reads, writes = [], []
    for k in range(cycles):
        started = time.perf_counter()
        driver.read_channels_v()
        reads.append(time.perf_counter() - started)
        started = time.perf_counter()
        driver.write_outputs_v([1.0 + (k % 100) * 0.01, 2.0])
        writes.append(time.perf_counter() - started)
    return reads, writes


def _find_doubles() -> tuple[Path | None, Path, Path]:
    """tests/helpers of the checkout this qtsd runs from, or else of the checkout the shell is in.

    After `pip install .` the package no longer sits in its checkout, but a
    bench run from the checkout (or a directory below it) still finds them.
    """
    here = Path(__file__).resolve().parents[3]
    cwd = Path.cwd().resolve()
    roots = [here, cwd, *cwd.parents]
    for root in roots:
        doubles = root / "tests" / "helpers"
        if (doubles / "shared.py").is_file() and (root / "drivers" / "daqnavi.py").is_file():
            return doubles, here, cwd
    return None, here, cwd


def _load_double_builder(doubles: Path):
    """The checkout's tests/helpers/shared.py (the C doubles' builder and shared region), loaded by its path.

    It is the tests' module, not a part of qtsd: loading the one file keeps
    tests/ off the import path, where its names could shadow installed ones.
    """
    import importlib.util

    spec = importlib.util.spec_from_file_location("qtsd_bench_doubles_shared", doubles / "shared.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def run_driver_bench(cycles: int) -> None:
    """Per-cycle read and write time of each hardware driver against its test double or emulator.

    The C doubles are compiled from a source checkout's tests/helpers (gcc
    needed); the ADAM driver talks to the emulator over a real pty, which
    is instant where a 9600 baud RS-485 line takes about 1 ms per character.
    """
    import shutil

    from drivers import make_driver
    from drivers.adam_emulator import Adam4017, Adam4024, AdamBus, BusServer, PtyPort
    from qtsd.config import parse_config

    doubles, here, cwd = _find_doubles()
    print(f"qtsd bench --drivers: {cycles} cycles of one read (4 inputs) and one write (2 outputs) per driver")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        rows = []
        if doubles is None:
            print(f"  daqnavi, comedi: skipped: their C doubles are in a qtsd source checkout's tests/helpers/; "
                  f"run this from the checkout (looked in {here}, and in {cwd} and above)")
        elif shutil.which("gcc") is None:
            print(f"  daqnavi, comedi: skipped: compiling the C doubles in {doubles} needs gcc, not found on PATH")
        else:
            shared = _load_double_builder(doubles)
            Region, build_double = shared.Region, shared.build_double
            region = Region(tmp / "region")
            region.set_description("USB-4716,BID#0")
            region.serve(range(16), [2.64] * 16)
            os.environ["QTSD_DAQNAVI_REGION"] = str(region.path)
            for kind, source, soname, extra in [
                ("daqnavi", "daqnavi_double.c", "libbiodaq.so", {}),
                ("comedi", "comedi_double.c", "libcomedi.so.0", {"device": str(region.path)}),
            ]:
                lib = build_double(source, tmp, soname)
                for n in (1, 8):
                    d = make_driver(parse_config({"driver": {"kind": kind, "library": str(lib), "oversampling": n,
                                                             **extra}}))
                    d.open()
                    rows.append((f"{kind} (C double){', oversampling ' + str(n) if n > 1 else ''}",
                                 *_time_driver(d, cycles)))
                    d.close()
        pty = PtyPort()
        bus = AdamBus([Adam4017(1, lambda: [12.0] * 8), Adam4024(2)], checksum=True)
        server = BusServer(bus, pty.master_fd).start()
        d = make_driver(parse_config({"driver": {"kind": "adam", "port": pty.slave_path, "checksum": True}}))
        d.open()
        rows.append(("adam (emulator over a pty, checksums)", *_time_driver(d, min(cycles, 1000))))
        d.close()
        server.stop()
        pty.close()
    for label, reads, writes in rows:
        print(f"{label}:\n  read  {_stats(reads)}\n  write {_stats(writes)}")


RELINEARISE_STEP_CYCLES = 50  # cycles between two setpoint steps of --relinearise


def relinearise_setpoints(config, count: int, seed: int = 12):
    """``count`` reachable setpoints (h2, h4): the model's steady states at random flows within the
    flow limits whose upper tanks stay 5 mm under the level limit; every fourth is the operating
    point again, so the kept designs are timed too."""
    from qtsd.plant.physics import steady_state_levels

    rng, tanks, lim = np.random.default_rng(seed), config.model.tanks(), config.limits
    home = steady_state_levels(config.model.operating_flows_m3s, tanks)
    out = []
    while len(out) < count:
        if len(out) % 4 == 3:
            out.append((float(home[1]), float(home[3])))
            continue
        h = steady_state_levels(rng.uniform(lim.flow_min_m3s, lim.flow_max_m3s, 2), tanks)
        if max(h[0], h[2]) < lim.level_max_m - 0.005:
            out.append((float(h[1]), float(h[3])))
    return out


def _relinearising_run(config, cycles: int):
    """Steps on the perfect-model plant as the runner makes them: the step (read to write), then the
    work between cycles, each timed. Per cycle: (step_s, between_s, relinearised, on the configured
    model: a return there swaps in the design built at start), and the steps' StepTimes."""
    ctl = OffsetFreeMpc(config)
    tanks, period = config.model.tanks(), config.controller.period_s
    setpoints = relinearise_setpoints(config, cycles // RELINEARISE_STEP_CYCLES + 1)
    h, rows, times = tuple(ctl.model.operating_levels_m), [], StepTimes()
    for k in range(cycles):
        r = _timed_step(ctl, times, h, setpoints[k // RELINEARISE_STEP_CYCLES])
        stepped = time.perf_counter()
        ctl.between_cycles()
        home = bool(np.array_equal(r.operating_flows_m3s, config.model.operating_flows_m3s))
        rows.append((times.wall_s[-1], time.perf_counter() - stepped, bool(r.relinearised), home))
        h = integrate(h, r.flows_m3s, tanks, period)
    return ctl, rows, times


def run_relinearise_bench(config_path, cycles: int) -> None:
    """`qtsd bench --relinearise`: the cycle time of model.linearisation = "target", and the far step's IAE.

    The perfect-model plant (eq. (1) with the model's parameters) steps between random reachable
    setpoints RELINEARISE_STEP_CYCLES cycles apart, with each linearisation. A re-linearising cycle
    is the cycle whose target moved beyond the threshold and the first cycle on the new model; the
    rebuild runs between them, after the first one's write, and is timed on its own. Then issue 12's
    step from the operating point to 142.5/100 mm, with each linearisation, noise-free.
    """
    from qtsd.config import parse_config

    config = load_config(config_path)
    data = config.model_dump()
    data["model"]["linearisation"] = "target"
    target = parse_config(data)
    data["model"]["linearisation"] = "fixed"
    fixed = parse_config(data)
    ctl, rows, times = _relinearising_run(target, cycles)
    _, fixed_rows, fixed_times = _relinearising_run(fixed, cycles)
    least = _least(times, [_relinearising_run(target, cycles)[2] for _ in range(MIN_ROUNDS - 1)])
    switched = [k for k, row in enumerate(rows) if row[2]]
    print(f"qtsd bench --relinearise: {cycles} cycles on the perfect-model plant, a random reachable setpoint every "
          f"{RELINEARISE_STEP_CYCLES} cycles (every fourth the operating point), threshold "
          f"{target.model.relinearise_threshold_m * 1e3:g} mm; {len(switched)} re-linearisations, "
          f"{ctl.kept_operating_points} operating points kept")
    _print_relinearised_cycles(rows, fixed_rows, times, fixed_times, least, switched)
    _print_far_step(config, data)
    load_1min = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"conditions: load average {load_1min:.2f} over the last minute, {os.cpu_count()} CPUs")


def _print_relinearised_cycles(rows, fixed_rows, times, fixed_times, least, switched) -> None:
    """--relinearise's step times: the re-linearising cycles, the others, each path, the work between cycles."""
    around = {j for k in switched for j in (k - 1, k) if j >= 0}
    relinearising = [rows[k][0] for k in sorted(around)]
    other = [row[0] for k, row in enumerate(rows) if k not in around]
    rebuilds = [rows[k - 1][1] for k in switched if k >= 1 and not rows[k][3]]
    swaps = [rows[k - 1][1] for k in switched if k >= 1 and rows[k][3]]
    checks = [row[1] for k, row in enumerate(rows) if k + 1 not in switched]
    print("the step, read to write (observer, target, QP):")
    if relinearising:
        print(f"  re-linearising cycle (target moved; first on the new model): {_stats(relinearising)}")
        # the same setpoint steps' cycles without re-linearisation: what the QP of a transient costs anyway
        print(f"  the same cycles, linearisation fixed:                       "
              f"{_stats([fixed_rows[k][0] for k in sorted(around)])}")
    print(f"  other cycle, linearisation target:                          {_stats(other)}")
    step_t, step_f = np.array([r[0] for r in rows]), np.array([r[0] for r in fixed_rows])
    print(f"  every cycle, linearisation target:                          {_stats(step_t)}")
    print(f"  every cycle, linearisation fixed:                           {_stats(step_f)}")
    print(f"  target / fixed, every cycle: median {np.median(step_t) / np.median(step_f):.2f}, "
          f"p99 {np.percentile(step_t, 99) / np.percentile(step_f, 99):.2f}")
    if relinearising:
        print(f"  re-linearising cycle, this thread's CPU time:               "
              f"{_stats([times.cpu_s[k] for k in sorted(around)])}")
    print(f"  every cycle, linearisation target, this thread's CPU time:  {_stats(times.cpu_s)}")
    if relinearising:
        print(f"  re-linearising cycle, its least of {MIN_ROUNDS} runs:               "
              f"{_stats([least[k] for k in sorted(around)])}")
    print(f"  every cycle, linearisation target, its least of {MIN_ROUNDS} runs:  {_stats(least)}")
    print("  linearisation target, each path:")
    _print_paths(times)
    print("  linearisation fixed, each path:")
    _print_paths(fixed_times)
    print("the work between cycles, after the write:")
    if rebuilds:
        print(f"  rebuild at a new operating point ({len(rebuilds):3d}):                  {_stats(rebuilds)}")
    if swaps:
        print(f"  return to the configured point, kept design ({len(swaps):3d}):       {_stats(swaps)}")
    print(f"  the threshold check alone (every other cycle):              {_stats(checks)}")


def _print_far_step(config, data) -> None:
    """--relinearise's far step (issue 12): from the operating point to 142.5/100 mm, with each linearisation."""
    from qtsd.config import parse_config
    from qtsd.scenario import parse_scenario

    start = [float(x) for x in build_far_start(config)]
    for lin in ("fixed", "target"):
        data["model"]["linearisation"] = lin
        scenario = parse_scenario({
            "duration_s": 1500.0, "plant": {"gamma_a": config.model.gamma_a, "gamma_b": config.model.gamma_b,
                                            "initial_levels_m": start, "sensor_noise_std_m": 0.0},
            "setpoint": [{"at_s": 0.0, "h2_m": start[1], "h4_m": start[3]},
                         {"at_s": 100.0, "h2_m": 0.1425, "h4_m": 0.100}]})
        s = run_scenario(scenario, parse_config(data))
        g = s.segments[1]
        print(f"step to 142.5/100 mm, linearisation {lin:6s}: IAE h2 {g.iae_h2_m_s * 1e3:7.1f}, "
              f"h4 {g.iae_h4_m_s * 1e3:7.1f}, sum {(g.iae_h2_m_s + g.iae_h4_m_s) * 1e3:7.1f} mm*s; "
              f"worst level-limit violation {s.worst_level_violation_m * 1e3:.3f} mm")


def build_far_start(config):
    """The configured operating point's steady levels (eq. (5)), where the far step starts."""
    from qtsd.plant.physics import steady_state_levels

    return steady_state_levels(config.model.operating_flows_m3s, config.model.tanks())
