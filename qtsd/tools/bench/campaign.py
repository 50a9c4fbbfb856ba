"""`qtsd bench --campaign`: the dry run's speed inside a campaign against a bare loop, 1 -> 2 workers, 1,000 runs.

The runs are the Table II experiment cut to 600 s (150 cycles), over a grid of gamma_a
with the sensor noise drawn, recording off as in a campaign without --logs.
- per core: runs/s of a campaign on one LocalCluster worker (from its first run submitted
  to its last row written) against a bare loop of run_scenario in this process, on the same
  runs, the loop timed before and after the campaign (the machine's load moves);
- the same campaign on two workers, and the ratio;
- a campaign of ``--campaign-runs`` runs (1,000 by default) of the paper's Table II experiment (1500 s,
  375 cycles: qtsd.scenario.DEFAULT_SCENARIO) on every core, from the first run submitted to the last
  row, and with the check of every run and the tables written; and its CPU time a run, of the workers'
  processes and of this one (the client, the scheduler and the nannies), which the load of other
  programs moves far less than the wall time: with a core to each worker, 1,000 runs would take
  1,000 x the workers' CPU a run / the workers.
One LocalCluster serves all three (grown from 1 worker to 2, then to every core): its start,
a few seconds, is in none of the figures.
Figures only; nothing is asserted.
"""

from __future__ import annotations

import io
import os
import tempfile
import time
from pathlib import Path

import numpy as np

ROUNDS = 2

SCENARIO = """\
duration_s = 600.0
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
at_s = 300.0
h2_m = 0.110
h4_m = 0.080
"""


# The Table II experiment as qtsd.scenario.DEFAULT_SCENARIO has it (its test holds the two equal).
TABLE_II_SCENARIO = SCENARIO.replace("duration_s = 600.0", "duration_s = 1500.0").replace("at_s = 300.0", "at_s = 500.0")


def _spec(folder: Path, runs: int, seed: int, scenario: str = SCENARIO) -> Path:
    (folder / f"scenario-{seed}.toml").write_text(scenario)
    samples = max(1, runs // 4)
    (folder / f"spec-{seed}.toml").write_text(
        f'scenario = "scenario-{seed}.toml"\nsamples = {samples}\nseed = {seed}\n[grid]\n"plant.gamma_a" = [0.3, 0.35, 0.4, 0.45]\n'
        '[random]\n"plant.sensor_noise_std_m" = { uniform = [2e-4, 8e-4] }\n')
    return folder / f"spec-{seed}.toml"


def _bare_loop(spec) -> tuple[float, float]:
    """What the campaign's workers do, in a plain loop here: parse the run's documents, run_scenario, no log
    and the record's summary fields only, the design of each configuration kept (as qtsd.campaign.worker
    runs it without --logs).

    Returns (runs per wall second, CPU seconds per run)."""
    from qtsd.campaign import runs
    from qtsd.campaign.worker import Designs
    from qtsd.config import parse_config
    from qtsd.sim.dry_run import run_scenario
    from qtsd.scenario import parse_scenario

    kept = Designs()
    started, cpu = time.perf_counter(), time.process_time()
    for i in range(spec.total_runs):
        p = runs.plan(spec, i)
        run_scenario(parse_scenario(p.scenario_doc), parse_config(p.config_doc), summary_only=True,
                     make_controller=kept.maker(p.config_doc))
    return spec.total_runs / (time.perf_counter() - started), (time.process_time() - cpu) / spec.total_runs


def _cpu_s() -> float:
    """On a worker: the CPU time of its whole process (the run, and Dask's threads around it)."""
    return time.process_time()


def _campaign(spec, out: Path, client):
    from qtsd.campaign.engine import run_campaign

    return run_campaign(spec, out, progress_stream=io.StringIO(), client=client)


def _busy(out: Path, outcome) -> float:
    """The share of the workers' time spent inside runs: what is left for the scaling to lose to Dask."""
    import json

    inside = sum(json.loads(line)["wall_s"] for line in (out / "results.jsonl").read_text().splitlines())
    return inside / (outcome.workers * outcome.compute_s)


def run_campaign_bench(runs: int = 40, campaign_runs: int = 1000) -> None:
    from qtsd.campaign.engine import require_engine
    from qtsd.campaign.spec import load_spec

    require_engine()
    cores = len(os.sched_getaffinity(0))
    with tempfile.TemporaryDirectory(prefix="qtsd-bench-campaign-") as tmp:
        folder = Path(tmp)
        spec = load_spec(_spec(folder, runs, seed=1))
        print(f"campaign benchmark: {spec.total_runs} runs of 600 s (150 cycles), recording off; {cores} core(s)")
        # One LocalCluster, as `qtsd campaign` starts it (processes of one thread), grown from 1 worker to 2
        # and then to every core: its start is paid once and is not in these figures.
        from qtsd.campaign.engine import close_cluster, embedded_cluster

        client, cluster = embedded_cluster(1)
        # Rounds of bare loop / campaign, the loop once more at the end: each campaign is set against the
        # loops around it (wall time, which the other load on the machine moves), and its workers' CPU time
        # per run against the loop's (which that load moves far less).
        walls, cpus, rate1 = [], [], 0.0
        bare_rate, bare_cpu = _bare_loop(spec)
        for r in range(ROUNDS):
            cpu0 = sum(client.run(_cpu_s).values())
            one = _campaign(spec, folder / f"one-{r}", client)
            cpu_per_run = (sum(client.run(_cpu_s).values()) - cpu0) / one.computed
            rate = one.computed / one.compute_s
            next_rate, next_cpu = _bare_loop(spec)
            walls.append(rate / ((bare_rate + next_rate) / 2))
            cpus.append(((bare_cpu + next_cpu) / 2) / cpu_per_run)
            print(f"  round {r + 1}: bare loop {bare_rate:.2f} then {next_rate:.2f} runs/s ({1e3 * bare_cpu:.0f}, "
                  f"{1e3 * next_cpu:.0f} ms CPU a run); campaign on 1 worker {rate:.2f} runs/s "
                  f"({1e3 * cpu_per_run:.0f} ms CPU a run)")
            bare_rate, bare_cpu, rate1 = next_rate, next_cpu, max(rate1, rate)
        print(f"  per core, campaign / bare loop: {100 * float(np.median(walls)):.1f} % by wall time, "
              f"{100 * float(np.median(cpus)):.1f} % by CPU time (median of {ROUNDS} rounds)")
        cluster.scale(2)
        client.wait_for_workers(2, timeout=120)
        two = _campaign(spec, folder / "two", client)
        rate2 = two.computed / two.compute_s
        print(f"  campaign on 2 workers {rate2:.2f} runs/s -> {rate2 / rate1:.2f}x one worker (its best round); "
              f"the workers were inside a run {100 * _busy(folder / 'two', two):.1f} % of the time "
              f"(1 worker: {100 * _busy(folder / f'one-{ROUNDS - 1}', one):.1f} %)")
        big = load_spec(_spec(folder, campaign_runs, seed=2, scenario=TABLE_II_SCENARIO))
        cluster.scale(cores)
        client.wait_for_workers(cores, timeout=120)
        cpu0, own0 = sum(client.run(_cpu_s).values()), time.process_time()
        many = _campaign(big, folder / "big", client)
        workers_cpu = (sum(client.run(_cpu_s).values()) - cpu0) / many.computed
        own_cpu = (time.process_time() - own0) / many.computed
        close_cluster(client, cluster)
        print(f"  campaign of {big.total_runs} Table II runs (1500 s, 375 cycles), {many.workers} workers: {many.computed / many.compute_s:.2f} runs/s "
              f"({many.compute_s:.1f} s, inside a run {100 * _busy(folder / 'big', many):.1f} % of the time), "
              f"{many.total / many.wall_s:.2f} runs/s with the check of every run and the tables ({many.wall_s:.1f} s)")
        print(f"  its CPU a run: the workers {1e3 * workers_cpu:.1f} ms, this process (client, scheduler, nannies, the "
              f"check, the tables) {1e3 * own_cpu:.1f} ms; with a core to each worker, {big.total_runs} runs would take "
              f"{big.total_runs * workers_cpu / many.workers:.1f} s")
    # Timings on a shared machine move with its load; say what it was.
    print(f"conditions: load average {os.getloadavg()[0]:.2f} over the last minute, {os.cpu_count()} CPUs")
