"""Running a campaign on Dask: an embedded LocalCluster, or any scheduler by its address.

The client checks every run first (qtsd.campaign.runs.check_all), then keeps at most
``IN_FLIGHT_PER_WORKER`` tasks per worker submitted, each of up to ``RUNS_PER_TASK`` runs, and
writes each row as its task finishes (qtsd.campaign.results). A run already in DIR is not run
again. Dask reruns the tasks of a worker that died (up to ``distributed.scheduler.allowed-failures``
times, then their runs are recorded as "lost" and run again by the next resume); ``RETRIES``
covers a task that raised outside the dry run (the dry run's own errors are rows, see
qtsd.campaign.worker).
"""

from __future__ import annotations

import logging
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

from qtsd import ONE_BLAS_THREAD
from qtsd.campaign import runs
from qtsd.campaign.results import ResultStore, cell
from qtsd.campaign.spec import CampaignSpec
from qtsd.errors import QtsdError

IN_FLIGHT_PER_WORKER = 3  # tasks: enough that no worker waits for the client; few enough that memory stays flat
# Runs a task holds at most. Dask costs each task about 5 ms of CPU in the client's process (its scheduler
# and nannies) and 3 ms on the worker, measured on the 2-core sandbox (2026-12-21, load ~25): beside a
# Table II run of ~150 ms that is 5 %, on the same cores as the runs. Eight runs a task make it under 1 %
# and lose at most eight runs to a killed worker or client. Towards the end the tasks get smaller
# (_Dispatch.batch_size), so that no worker waits for another's last task; with --logs a task is one run
# (a log is the large part of a row, and the client holds what is in flight).
RUNS_PER_TASK = 8
RETRIES = 2
PROGRESS_EVERY_S = 5.0  # a line this often when stderr is not a terminal
WORKERS_EVERY_S = 2.0  # how often the client asks the scheduler how many workers it has
# One BLAS thread per worker process (qtsd.ONE_BLAS_THREAD, which every command also takes unless the user
# set a count): on the controller's 4x4 to 30x30 matrices OpenBLAS's thread pool costs more than it gives
# (issue 21: a worker of one BLAS thread spent 90 ms of CPU a run, a bare loop in a process with the
# default pool 150 ms on the same runs), and a worker per core already fills the machine. Dask's nanny sets
# the same by default (distributed.nanny.pre-spawn-environ); said here so that a user's Dask configuration
# cannot undo it. Another scheduler's workers have their own environment.
# The embedded cluster's housekeeping: Dask checks each event loop's health every 20 ms and samples the
# system (CPU, memory, I/O) every 500 ms, for warnings and dashboards a campaign does not show. In this
# process (the scheduler and a nanny per worker) that cost 29-42 ms of CPU a second, 14 with these
# intervals (2-core sandbox, load ~25, 2026-12-21): CPU the runs on the same cores do not get.
# A worker also samples the stack of its running task every 10 ms for the dashboard's profile, and
# reads its own memory every 100 ms: an idle worker spent 33-38 ms of CPU a second, busy ones 8-13 ms
# a Table II run beside the run's own thread; with no profile and the memory read every second,
# 3-4 ms a second and 1.6-2.3 ms a run (2-core sandbox, load 15-50, 2026-12-21). A second is still
# soon enough for the memory limit (the worker pauses at 80 %, its nanny restarts it at 95 %): a run
# holds a few MB.
QUIET_HOUSEKEEPING = {"distributed.admin.tick.interval": "1s", "distributed.admin.system-monitor.interval": "2s",
                      "distributed.worker.profile.enabled": False, "distributed.worker.memory.monitor-interval": "1s"}


@dataclass
class CampaignOutcome:
    """What a campaign command did: runs reused, computed, failed and lost, and how long it took."""

    total: int
    reused: int
    computed: int
    failed: int
    lost: int
    wall_s: float  # the whole command: the check, the cluster's start, the runs, the tables
    workers: int
    compute_s: float = 0.0  # from the first run submitted to the last row written: the cluster's speed

    @property
    def runs_per_s(self) -> float:
        return self.computed / self.wall_s if self.wall_s > 0 else 0.0


def time_left(seconds: float) -> str:
    """HH:MM:SS, with the whole days before it ("3 d 01:04:18"): a campaign of days must not look like hours."""
    days, rest = divmod(round(seconds), 86400)
    hours, rest = divmod(rest, 3600)
    text = f"{hours:02d}:{rest // 60:02d}:{rest % 60:02d}"
    return f"{days} d {text}" if days else text


class Progress:
    """A bar on a terminal (runs done, runs/s, time left); a line every few seconds otherwise."""

    def __init__(self, total: int, reused: int, stream=None):
        self.total, self.done, self.started = total, reused, time.perf_counter()
        self.reused = reused
        self.stream = stream or sys.stderr
        self.tty = self.stream.isatty()
        self._last = 0.0

    def update(self, n: int = 1, final: bool = False) -> None:
        self.done += n
        now = time.perf_counter()
        if not final and now - self._last < (0.2 if self.tty else PROGRESS_EVERY_S):
            return
        self._last = now
        elapsed = now - self.started
        rate = (self.done - self.reused) / elapsed if elapsed > 0 else 0.0
        left = (self.total - self.done) / rate if rate > 0 else float("nan")
        left_text = time_left(left) if left == left else "--:--:--"
        text = f"{self.done}/{self.total} runs  {rate:.1f} runs/s  {left_text} left"
        if self.tty:
            width = 30
            filled = int(width * self.done / max(self.total, 1))
            self.stream.write(f"\r[{'#' * filled}{'.' * (width - filled)}] {text}" + ("\n" if final else ""))
        else:
            self.stream.write(f"campaign: {text}\n")
        self.stream.flush()


def require_engine() -> None:
    """QtsdError in one line unless Dask's distributed scheduler and pyarrow (the parquet writer) import."""
    try:
        import dask.distributed  # noqa: F401
        import pyarrow.parquet  # noqa: F401
    except ImportError as e:
        raise QtsdError(f"qtsd campaign needs Dask and pyarrow ({e.name} is missing): "
                        "pip install '.[campaign]' in the qtsd clone") from None


def _client(workers: int | None, scheduler: str | None):
    """A distributed Client and the cluster it owns (None for an existing scheduler)."""
    from dask.distributed import Client

    if scheduler:
        try:
            return Client(scheduler, timeout="10s"), None
        except (OSError, TimeoutError, ValueError) as e:
            raise QtsdError(f"--scheduler {scheduler}: cannot connect: {e}") from None
    n = workers or len(os.sched_getaffinity(0))
    # Processes of one thread each: a dry run holds the GIL, so threads would not run side by side.
    return embedded_cluster(n)


def embedded_cluster(n_workers: int):
    """A LocalCluster of ``n_workers`` processes of one thread and one BLAS thread, quiet housekeeping; its Client."""
    import dask
    from dask.distributed import Client, LocalCluster

    # the workers read Dask's configuration from their environment (DASK_ and the key, "__" for ".")
    env = {**ONE_BLAS_THREAD, **{"DASK_" + k.upper().replace(".", "__").replace("-", "_"): str(v)
                                 for k, v in QUIET_HOUSEKEEPING.items()}}
    with dask.config.set(QUIET_HOUSEKEEPING):  # the scheduler and the nannies read it as they start
        cluster = LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True, dashboard_address=None,
                               silence_logs=logging.ERROR, env=env)
    return Client(cluster), cluster


def close_cluster(client, cluster) -> None:
    """Close the Client and the embedded cluster it owns, without a word from Dask.

    A worker's heartbeat that is in flight as the cluster closes fails, and the worker logs "Failed to
    communicate with scheduler during heartbeat" with a traceback (dask/distributed#7105; seen at the
    end of a `qtsd bench --campaign`): the end of the campaign, not a fault, and no user may see a
    traceback. So Dask's loggers are silenced first, on every worker and in this process (the scheduler,
    the nannies), for the close only: a heartbeat that fails while the runs go on is still logged. Another
    scheduler's workers (``cluster`` None) are left as they are: they serve on."""
    if cluster is None:  # another scheduler's workers are not ours to silence: they serve on
        client.close()
        return
    root = logging.getLogger("distributed")
    level = root.level
    try:
        from qtsd.campaign.worker import quiet_dask_log  # a module the workers have imported already

        client.run(quiet_dask_log, on_error="ignore")  # a worker that is gone has nothing to say
    except Exception:  # noqa: BLE001 - a client cut off (Ctrl-C, a lost scheduler) closes all the same
        pass
    root.setLevel(logging.CRITICAL + 1)
    try:
        client.close()
        cluster.close()
    finally:
        root.setLevel(level)


def _probe_workers(client) -> int:
    from qtsd.campaign.worker import probe

    try:
        client.wait_for_workers(1, timeout=60)
        client.run(probe)  # on every worker there is
    except Exception as e:  # a worker that cannot import qtsd answers with that error
        raise QtsdError(f"the Dask workers cannot run qtsd ({type(e).__name__}: {e}); "
                        "install qtsd where the workers run") from None
    return len(client.nthreads()) or 1


class _Dispatch:
    """The runs still to do, handed to Dask in tasks of a few runs, a few tasks per worker at a time, and
    each finished run stored."""

    def __init__(self, spec: CampaignSpec, out: Path, client, todo: list[int], logs: bool, store: ResultStore):
        self.spec, self.out, self.client, self.logs, self.store = spec, out, client, logs, store
        self.todo = list(todo)
        self.next = 0  # the first run of self.todo not handed out yet
        self.key_prefix = f"qtsd-campaign-{spec.fingerprint()[:12]}"
        self.plans: dict[str, list[runs.RunPlan]] = {}  # task key -> its runs
        self.counts = {"ok": 0, "failed": 0, "lost": 0}

    def batch_size(self, n_workers: int) -> int:
        """Runs in the next task: RUNS_PER_TASK, fewer once the runs left would not give every worker two
        full rounds of tasks in flight (down to one run a task at the end), one with --logs."""
        if self.logs:
            return 1
        left = len(self.todo) - self.next
        return max(1, min(RUNS_PER_TASK, left // (2 * IN_FLIGHT_PER_WORKER * max(n_workers, 1))))

    def submit(self, n_workers: int):
        """The next task's future, or None when every run has been handed out."""
        indices = self.todo[self.next:self.next + self.batch_size(n_workers)]
        if not indices:
            return None
        self.next += len(indices)
        plans = [runs.plan(self.spec, i) for i in indices]
        for p in plans:
            _write_run_files(self.out, p)
        key = f"{self.key_prefix}-{plans[0].run_id}-{len(plans)}"
        self.plans[key] = plans
        from qtsd.campaign.worker import execute_runs

        return self.client.submit(execute_runs, [(p.run_id, p.scenario_doc, p.config_doc) for p in plans], self.logs,
                                  key=key, retries=RETRIES, pure=False)

    def collect(self, future) -> int:
        """A finished task's rows (and logs) written, its future let go; how many runs it held."""
        plans = self.plans.pop(future.key)
        for p, row in zip(plans, _rows_of(future, plans)):
            log = row.pop("_log", None)
            if log is not None:
                (self.out / "runs" / f"{p.run_id}.mcap").write_bytes(log)
            self.store.append({"run_id": p.run_id, "index": p.index, "seed": p.seed,
                               **{k: cell(v) for k, v in p.params.items()}, **row})
            self.counts[row["status"]] += 1
        future.release()
        return len(plans)

    def run_all(self, n_workers: int, progress: Progress) -> int:
        """Keep IN_FLIGHT_PER_WORKER tasks per worker in flight until all are done; the workers seen at most."""
        from distributed import as_completed

        client = self.client
        queue = as_completed([], with_results=False, loop=client.loop)
        in_flight, checked_at = 0, 0.0
        while True:
            if time.perf_counter() - checked_at > WORKERS_EVERY_S:  # a cluster may grow
                n_workers, checked_at = max(n_workers, len(client.nthreads())), time.perf_counter()
            while in_flight < IN_FLIGHT_PER_WORKER * max(n_workers, 1):
                future = self.submit(n_workers)
                if future is None:
                    break
                queue.add(future)
                in_flight += 1
            if in_flight == 0:
                return n_workers
            future = next(queue)
            in_flight -= 1
            progress.update(self.collect(future))


def run_campaign(spec: CampaignSpec, out: Path, workers: int | None = None, scheduler: str | None = None,
                 logs: bool = False, force: bool = False, progress_stream=None, client=None) -> CampaignOutcome:
    """Run what DIR does not hold yet; ``client``: an existing distributed Client to use (and leave open)."""
    runs.check_all(spec)  # nothing runs unless every run is valid
    require_engine()
    store = ResultStore(out, spec, force)
    todo = [i for i in range(spec.total_runs) if store.done.get(runs.run_id(spec, i)) not in ("ok", "failed")]
    reused = spec.total_runs - len(todo)
    counts = {"ok": 0, "failed": 0, "lost": 0}
    started = time.perf_counter()
    own = client is None
    cluster = None
    try:
        if todo and own:
            client, cluster = _client(workers, scheduler)
        n_workers = _probe_workers(client) if todo else 0
        progress = Progress(spec.total_runs, reused, progress_stream)
        first_submit = time.perf_counter()
        if todo:
            dispatch = _Dispatch(spec, out, client, todo, logs, store)
            n_workers = dispatch.run_all(n_workers, progress)
            counts = dispatch.counts
        compute_s = time.perf_counter() - first_submit
        progress.update(0, final=True)
        store.write_tables()
    finally:
        store.close()
        if client is not None and own:
            close_cluster(client, cluster)
    return CampaignOutcome(spec.total_runs, reused, len(todo), counts["failed"], counts["lost"],
                           time.perf_counter() - started, n_workers, compute_s)


def _rows_of(future, plans: list[runs.RunPlan]) -> list[dict]:
    """The worker's rows, or a "lost" row for each run when Dask could not run the task (its worker died
    too often, ...)."""
    from asyncio import CancelledError  # a BaseException: a task the scheduler dropped

    try:
        return future.result()
    except (Exception, CancelledError) as e:
        return [{"run_id": p.run_id, "status": "lost", "error": f"{type(e).__name__}: {e}"} for p in plans]


def _write_run_files(out: Path, p: runs.RunPlan) -> None:
    """runs/<id>.toml, the run's exact scenario, and runs/<id>.config.toml when it has a configuration."""
    base = out / "runs" / p.run_id
    cmd = f"qtsd sim {base}.toml" + (f" --config {base}.config.toml" if p.config_doc else "")
    header = f"campaign run {p.run_id}: reproduce with\n  {cmd}"
    Path(f"{base}.toml").write_text(runs.to_toml(p.scenario_doc, header))
    if p.config_doc:
        Path(f"{base}.config.toml").write_text(runs.to_toml(p.config_doc, f"configuration of campaign run {p.run_id}"))


def report(o: CampaignOutcome, out: Path, summary: Path) -> str:
    where = f"on {o.workers} worker(s)" if o.workers else "nothing to run"
    lines = [f"campaign: {o.total} runs, {o.reused} reused from {out}, {o.computed} run {where} "
             f"in {o.wall_s:.1f} s ({o.runs_per_s:.2f} runs/s)"]
    if o.failed or o.lost:
        lines.append(f"  {o.failed} failed (their error is in the table), {o.lost} lost (run again by the same command)")
    lines.append(f"  results: {out / 'results.parquet'}, {out / 'results.csv'}; summary: {summary}")
    return "\n".join(lines)
