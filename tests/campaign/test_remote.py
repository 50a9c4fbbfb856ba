"""`qtsd campaign --scheduler` on a real `dask scheduler` and two `dask worker` processes on loopback.

The same table as the LocalCluster; a Ctrl-C and a torn line, then a resume; a worker killed mid-campaign.
The worker kill is the last test of the module: it takes one of the two workers away.
"""

from __future__ import annotations

import pytest
import signal
import subprocess
import sys
import time

from conftest import SHORT_SCENARIO, cli_env, lines, table, write_spec
from helpers.fuzz_toml import run_cli

from qtsd.config import load_config
from qtsd.sim.dry_run import run_scenario
from qtsd.scenario import load_scenario

pytestmark = pytest.mark.slow  # starts processes or waits on the wall clock (tests/helpers/lanes.py)


def _wait_for_rows(out, n, proc, timeout_s=120.0):
    deadline = time.monotonic() + timeout_s
    while not ((out / "results.jsonl").exists() and len(lines(out)) >= n):
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
        time.sleep(0.01)


def test_a_remote_scheduler_gives_the_same_table_as_the_local_cluster(dask_processes, local_campaign, tmp_path):
    spec, local_out, _ = local_campaign
    out = tmp_path / "remote"
    status, stdout, err, escaped = run_cli(["campaign", str(spec), "--out", str(out), "--scheduler",
                                            dask_processes.address])
    assert status == 0 and escaped is None, err
    assert "8 runs, 0 reused" in stdout and "on 2 worker(s)" in stdout
    assert table(out) == table(local_out)


def test_an_interrupted_campaign_resumes_with_only_the_missing_runs(dask_processes, local_campaign, tmp_path):
    """Ctrl-C (SIGINT) mid-campaign, then a line torn as a killed client leaves it; the same command resumes."""
    spec, local_out, _ = local_campaign
    out = tmp_path / "resumed"
    argv = ["campaign", str(spec), "--out", str(out), "--scheduler", dask_processes.address]
    proc = subprocess.Popen([sys.executable, "-m", "qtsd.cli", *argv], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=cli_env())
    _wait_for_rows(out, 2, proc)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130 and err.strip().splitlines()[-1] == "qtsd campaign: interrupted", err
    kept = len(lines(out))
    assert 2 <= kept < 8
    with open(out / "results.jsonl", "a") as f:
        # a run Dask lost (its worker died too often) is run again; then a torn last line, as a killed client leaves it
        f.write('{"run_id": "r000007", "status": "lost", "error": "KilledWorker: ..."}\n{"run_id": "r0000')
    status, stdout, err, escaped = run_cli(argv)
    assert status == 0 and escaped is None, err
    assert f"8 runs, {kept} reused" in stdout and f"{8 - kept} run on 2 worker(s)" in stdout
    assert table(out) == table(local_out)  # the same numbers as the campaign that was not interrupted


def test_a_worker_killed_mid_campaign_costs_only_its_runs_in_flight(dask_processes, tmp_path):
    # 900 s runs (225 cycles) so that the kill lands while both workers are busy
    spec = write_spec(tmp_path, 'scenario = "long.toml"\nsamples = 4\nseed = 5\n[grid]\n"plant.gamma_a" = [0.3, 0.45]\n')
    (tmp_path / "long.toml").write_text(SHORT_SCENARIO.replace("duration_s = 300.0", "duration_s = 900.0"))
    out = tmp_path / "out"
    proc = subprocess.Popen([sys.executable, "-m", "qtsd.cli", "campaign", str(spec), "--out", str(out), "--scheduler",
                             dask_processes.address], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=cli_env())
    _wait_for_rows(out, 2, proc)
    victim = dask_processes.workers[0]
    assert victim.poll() is None
    victim.send_signal(signal.SIGKILL)
    done_at_kill = len(lines(out))
    stdout, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err
    assert done_at_kill < 8 and "8 runs, 0 reused" in stdout
    rows = table(out)
    assert [r["status"] for r in rows] == ["ok"] * 8
    # every row is still its run's own numbers: a run the dead worker had is not lost nor mixed up
    for r in rows[::4]:
        scenario = load_scenario(out / "runs" / f"{r['run_id']}.toml")
        again = run_scenario(scenario, load_config(None))
        assert [(g.offset_h2_m, g.iae_h4_m_s) for g in again.segments] == [
            (r["seg1_offset_h2_m"], r["seg1_iae_h4_m_s"]), (r["seg2_offset_h2_m"], r["seg2_iae_h4_m_s"])]
