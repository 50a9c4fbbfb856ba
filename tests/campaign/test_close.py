"""The end of a campaign on the embedded cluster: no word from Dask, above all no traceback.

dask/distributed#7105: a worker's heartbeat in flight as the cluster closes fails, and the worker logs
"Failed to communicate with scheduler during heartbeat" with a traceback (seen at the end of a
`qtsd bench --campaign`). It is a race; here it is made certain on a real LocalCluster: the scheduler
holds every heartbeat 3 s before it answers, and each worker sends one just before the close.
"""

from __future__ import annotations

import subprocess
import sys

import pytest

from conftest import cli_env

# Run in a child: the workers' stderr is the child's, where a user's terminal would be.
CLOSE = r"""
import asyncio, sys, time
from qtsd.campaign.engine import close_cluster, embedded_cluster

def hold_heartbeats(dask_scheduler):
    answer = dask_scheduler.handlers["heartbeat_worker"]
    async def later(*args, **kwargs):
        await asyncio.sleep(3.0)
        return answer(*args, **kwargs)
    dask_scheduler.handlers["heartbeat_worker"] = later

async def heartbeat_now(dask_worker):
    asyncio.ensure_future(dask_worker.heartbeat())

if __name__ == "__main__":
    client, cluster = embedded_cluster(2)
    client.wait_for_workers(2, timeout=120)
    assert client.submit(sum, [1, 2]).result() == 3
    client.run_on_scheduler(hold_heartbeats)
    client.run(heartbeat_now)
    time.sleep(0.5)  # both heartbeats are with the scheduler now
    if sys.argv[1] == "qtsd":
        close_cluster(client, cluster)
    else:  # what the campaign did before: the client, then the cluster
        client.close()
        cluster.close()
    time.sleep(1.0)  # a worker that logs as it dies has had its time
    print("closed")
"""


def _close(*hows: str) -> list[subprocess.CompletedProcess]:
    """Each way of closing in a child of its own, the children side by side: each spends most of its time
    waiting (the heartbeats held 3 s, its sleeps), and each has its own cluster, ports and stderr."""
    children = [subprocess.Popen([sys.executable, "-c", CLOSE, how], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                 text=True, env=cli_env()) for how in hows]
    done = []
    try:
        for child in children:
            out, err = child.communicate(timeout=240)
            done.append(subprocess.CompletedProcess(child.args, child.returncode, out, err))
    finally:
        for child in children:
            if child.poll() is None:
                child.kill()
                child.wait()
    return done


@pytest.mark.slow
def test_closing_the_embedded_cluster_with_heartbeats_in_flight_prints_no_traceback():
    done, before = _close("qtsd", "client-then-cluster")
    assert done.returncode == 0 and done.stdout.strip() == "closed", done.stderr
    assert "Traceback" not in done.stderr and "heartbeat" not in done.stderr, done.stderr
    # the same race closed as before shows what a user saw: the harness does make the heartbeats fail
    assert before.returncode == 0, before.stderr
    assert "Failed to communicate with scheduler during heartbeat" in before.stderr
    assert "Traceback" in before.stderr
