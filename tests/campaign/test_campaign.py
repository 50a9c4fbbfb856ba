"""`qtsd campaign` on a real LocalCluster: the table, the run files that reproduce a row, resume, --force, --logs."""

from __future__ import annotations

import functools
import os

import pytest
import csv
import itertools
import math
import re
import shutil
import sys

import numpy as np

from conftest import table, write_spec
from helpers.fuzz_toml import run_cli

from qtsd.config import load_config
from qtsd.sim.dry_run import run_scenario
from qtsd.scenario import load_scenario

RUNS = 8  # GRID_SPEC: 2 x 2 grid points x 2 samples


@pytest.mark.slow
def test_local_cluster_writes_one_row_per_run_in_parquet_and_csv(local_campaign):
    spec, out, proc = local_campaign
    rows = table(out, drop=())
    assert [r["run_id"] for r in rows] == [f"r{i:06d}" for i in range(RUNS)]
    assert all(r["status"] == "ok" and r["error"] is None for r in rows)
    # the grid, the last key fastest, each point twice (its samples)
    points = [(r["plant.gamma_a"], r["controller.horizon"]) for r in rows]
    assert points == [p for p in itertools.product([0.3, 0.7], [20, 30]) for _ in range(2)]
    draws = [r["event.leak.area_m2"] for r in rows]
    assert len(set(draws)) == RUNS and all(0.0 <= d < 2e-6 for d in draws)
    with open(out / "results.csv", newline="") as f:
        as_csv = list(csv.DictReader(f))
    assert len(as_csv) == RUNS
    for r, c in zip(rows, as_csv):  # the CSV holds the same doubles as the parquet file
        assert float(c["seg2_offset_h4_m"]) == r["seg2_offset_h4_m"] and c["run_id"] == r["run_id"]
        assert c["gain_sign_differs"] == ("true" if r["gain_sign_differs"] else "false")
    assert "8 runs, 0 reused" in proc.stdout and "on 2 worker(s)" in proc.stdout
    assert re.search(r"campaign: 8/8 runs +[\d.]+ runs/s", proc.stderr)  # not a terminal: progress lines


@pytest.mark.slow
def test_the_gain_sign_and_unreachable_setpoints_are_marked(local_campaign):
    """Johansson, "The quadruple-tank process", IEEE TCST 8(3) 2000: the steady-state gain's determinant
    has the sign of gamma_1 + gamma_2 - 1 (here 1 - gamma_a - gamma_b, our gammas being the cross-flows);
    the model's 0.25/0.25 gives 0.5 > 0, so gamma_a = 0.7 with gamma_b = 0.35 flips it."""
    _, out, _ = local_campaign
    rows = table(out)
    for r in rows:
        assert r["gain_sign_differs"] == (1 - r["plant.gamma_a"] - 0.35 < 0)
    # Eq. (5): the outflows a2 sqrt(2 g h2), a4 sqrt(2 g h4) come from the split of q1, q2; a negative flow
    # is no steady state. Solved here on its own for the first setpoint (93.5, 67.5 mm), leak not yet open.
    g, a2, a4 = 9.8, 6.0e-6, 6.7e-6
    for gamma_a in (0.3, 0.7):
        split = np.array([[1 - gamma_a, 0.35], [gamma_a, 1 - 0.35]])
        q = np.linalg.solve(split, [a2 * math.sqrt(2 * g * 0.0935), a4 * math.sqrt(2 * g * 0.0675)])
        within = bool(np.all((q >= 4.15e-6) & (q <= 13.85e-6)))
        assert {r["seg1_reachable"] for r in rows if r["plant.gamma_a"] == gamma_a} == {within}, gamma_a
    assert {r["seg1_reachable"] for r in rows if r["plant.gamma_a"] == 0.7} == {False}
    summary = (out / "summary.md").read_text()
    assert "within 0.1 mm:" in summary and "gain sign" in summary and "unreachable" in summary
    # the runs whose result the safety layer decided are counted and marked, from their rows
    decided = [r for r in rows if any(r[f] for f in ("cycles_not_auto", "trips", "blind_stops", "gain_alarms"))]
    assert all(r["cycles_not_auto"] == sum(r[f"seg{k}_cycles_not_auto"] for k in (1, 2)) for r in rows)
    assert f"the safety layer, not the controller, decided a segment (cycles not in auto, trips, blind stops or gain " \
           f"alarms): {len(decided)} runs" in summary
    assert (out / "offsets.png").stat().st_size > 0 and (out / "heatmap.png").stat().st_size > 0


@pytest.mark.slow
def test_a_row_is_reproduced_by_qtsd_sim_on_its_run_file(local_campaign):
    _, out, _ = local_campaign
    row = table(out)[5]
    scenario_file, config_file = out / "runs" / "r000005.toml", out / "runs" / "r000005.config.toml"
    assert f"#   qtsd sim {scenario_file} --config {config_file}\n" in scenario_file.read_text()  # says how
    # in this process, bit for bit
    config = load_config(config_file)
    again = run_scenario(load_scenario(scenario_file, config), config)
    for k, seg in enumerate(again.segments, start=1):
        assert (seg.offset_h2_m, seg.offset_h4_m, seg.ripple_h2_m, seg.iae_h4_m_s) == (
            row[f"seg{k}_offset_h2_m"], row[f"seg{k}_offset_h4_m"], row[f"seg{k}_ripple_h2_m"], row[f"seg{k}_iae_h4_m_s"])
    # and what `qtsd sim` prints (mm, 3 decimals) is the row's numbers
    status, stdout, err, escaped = run_cli(["sim", str(scenario_file), "--config", str(config_file)])
    assert status == 0 and escaped is None, err
    printed = re.findall(r"^ +\d+-\d+ +[\d.]+ +[\d.]+ +([-+][\d.]+) +([-+][\d.]+)", stdout, re.M)
    assert printed == [(f"{row[f'seg{k}_offset_h2_m'] * 1e3:+.3f}", f"{row[f'seg{k}_offset_h4_m'] * 1e3:+.3f}")
                       for k in (1, 2)]


@pytest.mark.slow
def test_a_finished_campaign_run_again_reuses_every_run_without_a_cluster(local_campaign, tmp_path):
    spec, out, _ = local_campaign
    copy = tmp_path / "again"
    shutil.copytree(out, copy)
    status, stdout, err, escaped = run_cli(["campaign", str(spec), "--out", str(copy)])
    assert status == 0 and escaped is None, err
    assert "8 runs, 8 reused" in stdout and "nothing to run" in stdout
    assert table(copy) == table(out)


@pytest.mark.slow
def test_another_spec_in_the_same_directory_is_refused_unless_force(local_campaign, tmp_path):
    spec, out, _ = local_campaign
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    other = write_spec(tmp_path / "other", 'scenario = "short.toml"\nseed = 8\n[grid]\n"plant.gamma_a" = [0.3]\n')
    argv = ["campaign", str(other), "--out", str(copy), "--workers", "1"]
    status, _, err, _ = run_cli(argv)
    assert status == 2 and len(err.strip().splitlines()) == 1 and "--force" in err
    assert table(copy) == table(out)  # untouched
    status, stdout, err, escaped = run_cli(argv + ["--force", "--logs"])
    assert status == 0 and escaped is None, err
    assert "1 runs, 0 reused" in stdout and len(table(copy)) == 1
    assert sorted(p.name for p in (copy / "runs").iterdir()) == ["r000000.mcap", "r000000.toml"]
    from qtsd.recording.reader import read_run

    log = read_run(copy / "runs" / "r000000.mcap")
    assert len(log.cycles) == 75  # 300 s at 4 s: the run's own log


@pytest.mark.slow
def test_runs_batched_into_fewer_tasks_give_the_table_of_one_run_a_task(local_campaign, tmp_path, monkeypatch):
    """Dask's cost is paid per task (engine.RUNS_PER_TASK): the 8 runs on one worker, with one task in flight, go
    as tasks of 4, 2, 1 and 1 runs; every row is its run's own, as on two workers with a run a task."""
    from qtsd.campaign import engine

    spec, local_out, _ = local_campaign
    monkeypatch.setattr(engine, "IN_FLIGHT_PER_WORKER", 1)
    sizes = []
    collect = engine._Dispatch.collect
    monkeypatch.setattr(engine._Dispatch, "collect", lambda self, future: sizes.append(collect(self, future)) or sizes[-1])
    out = tmp_path / "batched"
    status, stdout, err, escaped = run_cli(["campaign", str(spec), "--out", str(out), "--workers", "1"])
    assert status == 0 and escaped is None, err
    assert sizes == [4, 2, 1, 1] and "8 runs, 0 reused" in stdout and "8 run on 1 worker(s)" in stdout
    assert table(out) == table(local_out)


def test_tasks_hold_up_to_eight_runs_and_fewer_at_the_end_so_no_worker_waits_for_another():
    from qtsd.campaign.engine import IN_FLIGHT_PER_WORKER, RUNS_PER_TASK, _Dispatch

    def sizes(total, workers, logs=False):
        d = _Dispatch.__new__(_Dispatch)  # only the counting: no spec, client or store
        d.todo, d.next, d.logs, taken = list(range(total)), 0, logs, []
        while d.next < total:
            taken.append(d.batch_size(workers))
            d.next += taken[-1]
        return taken

    thousand = sizes(1000, 2)
    assert sum(thousand) == 1000 and thousand[0] == RUNS_PER_TASK == 8 and len(thousand) < 1000 / 6
    # the last rounds: every worker's tasks in flight are of one run
    assert thousand[-2 * IN_FLIGHT_PER_WORKER:] == [1] * (2 * IN_FLIGHT_PER_WORKER)
    assert sizes(8, 2) == [1] * 8  # the tests' small campaign: a run a task, as before
    assert sizes(100, 2, logs=True) == [1] * 100  # a log is the large part of a row: one a task


def test_an_output_that_is_a_file_or_a_foreign_directory_is_refused(tmp_path):
    spec = write_spec(tmp_path, 'scenario = "short.toml"\n')
    (tmp_path / "mine").mkdir()
    (tmp_path / "mine" / "notes.txt").write_text("keep me")
    for out, words in ((tmp_path / "short.toml", "not a directory"), (tmp_path / "mine", "not a campaign directory")):
        status, _, err, escaped = run_cli(["campaign", str(spec), "--out", str(out)])
        assert escaped is None and status == 2 and words in err and len(err.strip().splitlines()) == 1
    assert (tmp_path / "mine" / "notes.txt").read_text() == "keep me"


def test_without_dask_the_command_says_what_to_install(tmp_path, monkeypatch):
    # A None in sys.modules makes an import raise ImportError (Python reference, "The module cache").
    for name in ("dask", "dask.distributed", "distributed"):
        monkeypatch.setitem(sys.modules, name, None)
    spec = write_spec(tmp_path, 'scenario = "short.toml"\n')
    status, _, err, escaped = run_cli(["campaign", str(spec), "--out", str(tmp_path / "o")])
    assert escaped is None and status == 2 and len(err.strip().splitlines()) == 1
    assert err.startswith("qtsd campaign: qtsd campaign needs Dask and pyarrow") and "pip install '.[campaign]' in the qtsd clone" in err


def test_progress_is_a_bar_on_a_terminal():
    import io

    from qtsd.campaign.engine import Progress

    class Terminal(io.StringIO):
        def isatty(self):
            return True

    screen = Terminal()
    bar = Progress(total=10, reused=4, stream=screen)
    bar.update(3, final=True)
    assert re.fullmatch(r"\r\[#{21}\.{9}\] 7/10 runs +[\d.]+ runs/s +\d\d:\d\d:\d\d left\n", screen.getvalue())


def test_the_time_left_of_a_campaign_of_days_says_the_days(monkeypatch):
    """As found: a spec of 10^6 runs showed "01:36:05 left" against about 73 h (the days were dropped)."""
    import io
    import types

    from qtsd.campaign import engine

    clock = [0.0]
    monkeypatch.setattr(engine, "time", types.SimpleNamespace(perf_counter=lambda: clock[0]))
    out = io.StringIO()
    bar = engine.Progress(total=1_000_000, reused=0, stream=out)
    clock[0] = 1000.0
    bar.update(3800, final=True)  # 3.8 runs/s: 996,200 runs are 262,157.9 s, 72.8 h
    shown = re.search(r"(?:(\d+) d )?(\d\d):(\d\d):(\d\d) left", out.getvalue())
    days, h, m, s = (int(x or 0) for x in shown.groups())
    assert abs(days * 86400 + h * 3600 + m * 60 + s - 996_200 / 3.8) <= 1, out.getvalue()
    assert "3 d 00:49:18 left" in out.getvalue()
    assert engine.time_left(59.6) == "00:01:00" and engine.time_left(86399.4) == "23:59:59"


@pytest.mark.slow
def test_a_run_the_safety_layer_decided_is_counted_and_marked_in_the_summary(local_campaign, tmp_path):
    # The grid's 300 s runs give the safety layer nothing to do (their rows say 0); one row is given a
    # blind stop, as a run whose tank was not seen for longer than its budget has it, and the summary rewritten
    import shutil

    import pyarrow as pa
    import pyarrow.parquet as pq

    from qtsd.campaign.spec import load_spec
    from qtsd.campaign.summary import write_summary

    spec_path, out, _ = local_campaign
    copy = tmp_path / "out"
    shutil.copytree(out, copy)
    t = pq.read_table(copy / "results.parquet")
    blind = t.column("blind_stops").to_pylist()
    assert blind == [0] * len(blind)
    blind[3] = 1
    t = t.set_column(t.schema.get_field_index("blind_stops"), "blind_stops", pa.array(blind, t.schema.field("blind_stops").type))
    pq.write_table(t, copy / "results.parquet")
    summary = write_summary(load_spec(spec_path), copy).read_text()
    assert "decided a segment (cycles not in auto, trips, blind stops or gain alarms): 1 runs" in summary
    run_id = t.column("run_id").to_pylist()[3]
    (row,) = [line for line in summary.splitlines() if line.startswith(f"| {run_id} |")]
    assert row.rstrip(" |").endswith("safety layer")


@pytest.mark.slow
def test_the_offsets_figure_reads_the_noise_in_mm_and_the_leak_in_mm2_on_plain_labelled_axes(local_campaign):
    # GRID_SPEC draws plant.sensor_noise_std_m around 5e-4 m and event.leak.area_m2 in [0, 2e-6] m^2: a lab
    # reads them as 0.5 mm and 0-2 mm^2, not as ticks of 1e-4 with a multiplier aside.
    import pyarrow.parquet as pq

    from qtsd.campaign.spec import load_spec
    from qtsd.campaign.summary import offsets_figure
    from qtsd.tools.plot import pyplot

    spec_path, out, _ = local_campaign
    t = pq.read_table(out / "results.parquet").to_pydict()
    plt = pyplot()
    fig = offsets_figure(plt, load_spec(spec_path), t)
    fig.canvas.draw()
    by_label = {ax.get_xlabel(): ax for ax in fig.axes}
    assert set(by_label) == {"plant.gamma_a", "controller.horizon", "plant.sensor_noise_std [mm]",
                             "event.leak.area [mm²]"}
    for label, key, factor in (("plant.sensor_noise_std [mm]", "plant.sensor_noise_std_m", 1e3),
                               ("event.leak.area [mm²]", "event.leak.area_m2", 1e6)):
        ax = by_label[label]
        assert ax.xaxis.get_offset_text().get_text() == ""  # no "1e-4" beside the axis
        ticks = [float(x.get_text().replace("−", "-")) for x in ax.get_xticklabels() if x.get_text()]
        lo, hi = ax.get_xlim()
        shown = [v for v in ticks if lo <= v <= hi]
        assert len(shown) >= 3 and all(abs(v) < 100 for v in shown)  # numbers of a few digits
        drawn = np.concatenate([c.get_offsets()[:, 0] for c in ax.collections])
        assert sorted(drawn) == pytest.approx(sorted(np.array(t[key]) * factor))  # every run, in the unit shown
    plt.close(fig)


def test_a_parameter_axis_is_in_the_unit_its_key_ends_in_and_a_per_metre_is_not_millimetres():
    from qtsd.campaign.summary import parameter_axis

    assert parameter_axis("plant.sensor_noise_std_m") == ("plant.sensor_noise_std [mm]", 1e3)
    assert parameter_axis("limits.flow_max_m3s") == ("limits.flow_max [ml/s]", 1e6)
    assert parameter_axis("plant.outlet_areas_m2") == ("plant.outlet_areas [mm²]", 1e6)
    assert parameter_axis("event.leak.at_s") == ("event.leak.at [s]", 1.0)
    assert parameter_axis("controller.level_limit_penalty_per_m") == ("controller.level_limit_penalty [1/m]", 1.0)
    assert parameter_axis("plant.gamma_a") == ("plant.gamma_a", 1.0)


@pytest.mark.slow
def test_the_embedded_clusters_workers_have_one_blas_thread_whatever_dasks_configuration_says_and_quiet_housekeeping():
    # A user's Dask configuration may drop the nanny's default; the campaign sets it itself (issue 21's hint:
    # OpenBLAS's pool costs more than it gives on these sizes). The variables are what OpenBLAS reads at start.
    import dask
    import distributed  # noqa: F401  (its defaults enter dask.config on import)

    from qtsd.campaign.engine import _client

    with dask.config.set({"distributed.nanny.pre-spawn-environ": {}}):
        client, cluster = _client(1, None)
    names = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
    try:
        # os.getenv by reference: a function of this module would make the worker import it, and with the whole
        # suite's sys.path its `from conftest import` finds another folder's conftest
        answers = {name: list(client.run(functools.partial(os.getenv, name)).values()) for name in names}
        # and its housekeeping at the quiet intervals (Dask's defaults: the loop's health every 20 ms, the system
        # monitor every 500 ms): the scheduler's and the nanny's in this process, the worker's in its own
        keys = ("distributed.admin.tick.interval", "distributed.admin.system-monitor.interval")
        workers = [list(client.run(functools.partial(dask.config.get, key)).values()) for key in keys]
        here = [{k: cb.callback_time for k, cb in server.periodic_callbacks.items() if k in ("tick", "monitor")}
                for server in (cluster.scheduler, *cluster.workers.values())]
        # the worker's own: no stack sample of its task every 10 ms (the dashboard's profile), its memory read
        # every second, not every 100 ms (a function of this test, sent by value: see os.getenv above)
        def intervals(dask_worker) -> dict:
            keep = ("tick", "monitor", "memory_monitor", "profile")
            return {k: cb.callback_time for k, cb in dask_worker.periodic_callbacks.items() if k in keep}

        worker_callbacks = list(client.run(intervals).values())

        def blas_threads() -> dict:
            # what each OpenBLAS the worker has loaded (numpy's and scipy's) says it runs, by its own call
            import ctypes
            import scipy.linalg  # noqa: F401  (loads scipy's OpenBLAS, as a run's design does)

            libs = sorted({line.split()[-1] for line in open("/proc/self/maps") if "openblas" in line})
            answers = {}
            for path in libs:
                lib = ctypes.CDLL(path)
                for name in ("openblas_get_num_threads", "scipy_openblas_get_num_threads64_",
                             "scipy_openblas_get_num_threads"):
                    if hasattr(lib, name):
                        answers[os.path.basename(path)] = getattr(lib, name)()
                        break
            return answers

        blas = list(client.run(blas_threads).values())
    finally:
        client.close()
        cluster.close()
    assert answers == {name: ["1"] for name in names}
    assert len(blas) == 1 and len(blas[0]) >= 1 and set(blas[0].values()) == {1}, blas
    assert workers == [["1s"], ["2s"]] and here == [{"tick": 1000, "monitor": 2000}] * 2
    assert worker_callbacks == [{"tick": 1000, "monitor": 2000, "memory_monitor": 1000}]
