"""`qtsd bench --recorder`: figures, not assertions. Recording cost, log size per day, replay speed.

The cycle records are those of a real dry run of the paper's scenario, run
for as many cycles as are recorded (each one distinct: a record repeated
within a compacted chunk would compress as it never does in a day), with the
fields the daemon adds (alarms, trips, timing). The daemon's mode is measured
as the daemon will use it: write the cycle, then commit, every cycle, through
RotatingRecorder. Then where the bytes go: per topic, and per field of the
cycle (what the compacted messages lose without it), at the compaction's
zstd level; and the Python calls a recorded cycle makes (cProfile), the
figure the machine's load cannot move, and where a message's time goes.
"""

from __future__ import annotations

import cProfile
import os
import pstats
import tempfile
import time
from pathlib import Path

import numpy as np
import orjson
import zstandard
from mcap.reader import make_reader

from qtsd import __version__
from qtsd.config import RecorderSection, load_config
from qtsd.recording.compaction import COMPACT_CHUNK_BYTES, COMPACT_ZSTD_LEVEL
from qtsd.recording.reader import read_run
from qtsd.recording.mcap_writer import McapWriter
from qtsd.recording.writer import Recorder, encode_cycle
from qtsd.tools.replay import replay
from qtsd.recording.rotation import RotatingRecorder
from qtsd.scenario import DEFAULT_SCENARIO
from qtsd.runtime.runner import DRY_RUN_COMMIT_CYCLES
from qtsd.sim.dry_run import run_scenario

DAY_S = 86400.0
# The daemon waits 30 s for its last compactions (qtsd.recording.rotation.COMPACT_WAIT_S) and lets them finish
# alone; the figure of the compacted files waits for them (on a loaded machine a niced one took over 30 s).
COMPACTION_WAIT_S = 600.0


def _stats(seconds) -> str:
    a = np.asarray(seconds) * 1e6
    return f"median {np.median(a):7.1f} us   p99 {np.percentile(a, 99):7.1f} us"


def _daemon_cycles(run, n: int, period_s: float) -> list[dict]:
    """n cycle records as the daemon will write them, from the dry run's, on a running clock, with timings
    that vary as measured ones do."""
    rng = np.random.default_rng(1)
    out = []
    for k in range(n):
        c = dict(run.cycles[k % len(run.cycles)])
        c.update(t_s=k * period_s, alarms=[], trips=[], start_error_s=float(rng.normal(3.1e-4, 5e-5)),
                 cycle_s=float(rng.normal(4.2e-3, 4e-4)), overrun=False, read_s=float(rng.normal(1.2e-3, 1e-4)),
                 write_s=float(rng.normal(2.1e-4, 2e-5)), cycle=k, skipped_deadlines=0)
        out.append(c)
    return out


def _record_daemon(directory: Path, cycles: list[dict], settings: RecorderSection, metadata):
    """Per-cycle times of write + commit and per-message times of write (cycles that rotated apart), and
    the bytes left on disk."""
    rec = RotatingRecorder(directory, settings, time.time_ns(), metadata)
    per_cycle, per_message, rotations = [], [], []
    for c in cycles:
        files = len(rec.files)
        started = time.perf_counter()
        rec.write("/qtsd/cycle", c["t_s"], c)
        written = time.perf_counter()
        rec.commit()
        if len(rec.files) == files:
            per_cycle.append(time.perf_counter() - started)
            per_message.append(written - started)
        else:
            rotations.append(time.perf_counter() - started)
    rec.close(wait_s=COMPACTION_WAIT_S)
    if rec.fault:
        raise RuntimeError(rec.fault)
    return per_cycle, per_message, rotations, sum(f.stat().st_size for f in rec.files)


def _record_dry_run(path: Path, run, metadata) -> tuple[list[float], float]:
    """Per-cycle times of the dry run's recording (cycle + plant), and its Python calls per cycle."""
    per_cycle = []
    profile = cProfile.Profile()
    with Recorder(path, time.time_ns(), metadata) as rec:
        for k, (c, p) in enumerate(zip(run.cycles, run.plant)):
            started = time.perf_counter()
            rec.write("/qtsd/cycle", c["t_s"], c)
            rec.write("/qtsd/sim/plant", p["t_s"], p)
            if (k + 1) % DRY_RUN_COMMIT_CYCLES == 0:
                rec.commit()
            per_cycle.append(time.perf_counter() - started)
    with Recorder(path, time.time_ns(), metadata) as rec:
        profile.enable()
        for k, (c, p) in enumerate(zip(run.cycles, run.plant)):
            rec.write("/qtsd/cycle", c["t_s"], c)
            rec.write("/qtsd/sim/plant", p["t_s"], p)
            if (k + 1) % DRY_RUN_COMMIT_CYCLES == 0:
                rec.commit()
        profile.disable()
    return per_cycle, pstats.Stats(profile).total_calls / len(run.cycles)


def _daemon_calls(directory: Path, cycles: list[dict], metadata) -> float:
    """Python calls of one daemon cycle's recording (write + commit, fsync off), from cProfile."""
    profile = cProfile.Profile()
    with Recorder(directory / "calls.mcap", time.time_ns(), metadata) as rec:
        profile.enable()
        for c in cycles:
            rec.write("/qtsd/cycle", c["t_s"], c)
            rec.commit()
        profile.disable()
    return pstats.Stats(profile).total_calls / len(cycles)


def _message_parts(cycles: list[dict]) -> str:
    """Where a daemon message's time goes (medians): its encoding (qtsd.recording.writer.encode_cycle), its JSON
    (orjson) and its MCAP record into the chunk (qtsd.recording.mcap_writer), with a chunk closed each cycle."""
    encoding, json, record = [], [], []
    with open(os.devnull, "wb") as sink:
        writer = McapWriter(sink)
        writer.start()
        channel = writer.register_channel("/qtsd/cycle", "json", writer.register_schema("s", "jsonschema", b"{}"))
        for k, c in enumerate(cycles):
            started = time.perf_counter()
            logged, _ = encode_cycle(c, False)
            encoded = time.perf_counter()
            data = orjson.dumps(logged, option=orjson.OPT_SERIALIZE_NUMPY)
            dumped = time.perf_counter()
            writer.add_message(channel, k, data, k, k)
            added = time.perf_counter()
            writer.flush()
            encoding.append(encoded - started)
            json.append(dumped - encoded)
            record.append(added - dumped)
    return (f"encoding {np.median(encoding) * 1e6:.1f} us, JSON {np.median(json) * 1e6:.1f} us, "
            f"MCAP record {np.median(record) * 1e6:.1f} us")


def _compressed(messages: list[bytes]) -> int:
    """zstd bytes of these messages as compaction packs them: 1 MiB chunks at its level."""
    total, chunk, size = 0, [], 0
    for m in messages:
        chunk.append(m)
        size += len(m)
        if size >= COMPACT_CHUNK_BYTES:
            total += len(zstandard.compress(b"".join(chunk), COMPACT_ZSTD_LEVEL))
            chunk, size = [], 0
    return total + (len(zstandard.compress(b"".join(chunk), COMPACT_ZSTD_LEVEL)) if chunk else 0)


def print_bytes_per_field(path: Path, top: int = 12) -> None:
    """Where a compacted file's bytes go: per topic (messages, compressed), and per field of /qtsd/cycle
    (what the compressed cycle messages lose without it)."""
    by_topic: dict[str, list[bytes]] = {}
    with open(path, "rb") as f:
        for _, channel, message in make_reader(f).iter_messages():
            by_topic.setdefault(channel.topic, []).append(message.data)
    size = path.stat().st_size
    cycles = by_topic.get("/qtsd/cycle", [])
    print(f"where the bytes go ({path.name}, {size / max(1, len(cycles)):.0f} B per cycle on disk):")
    for topic, messages in by_topic.items():
        print(f"  {topic:22s} {len(messages):6d} messages, {_compressed(messages) / len(messages):6.1f} B each compressed "
              f"({sum(map(len, messages)) / len(messages):6.0f} B of JSON)")
    print(f"  {'MCAP framing and index':22s} {(size - sum(_compressed(m) for m in by_topic.values())) / max(1, len(cycles)):6.1f} B "
          "per cycle (record headers, message indexes, summary)")
    if not cycles:
        return
    decoded = [orjson.loads(m) for m in cycles]
    whole = _compressed(cycles)
    rows = []
    for key in {k for d in decoded for k in d}:
        without = _compressed([orjson.dumps({k: v for k, v in d.items() if k != key}) for d in decoded])
        rows.append(((whole - without) / len(cycles), key))
    print(f"  per field of /qtsd/cycle, the {top} largest (B per cycle, compressed):")
    for b, key in sorted(rows, reverse=True)[:top]:
        print(f"    {key:24s} {b:6.1f}")


def run_recorder_bench(config_path, cycles: int) -> None:
    config = load_config(config_path)
    period = config.controller.period_s
    threads = os.environ.get("OPENBLAS_NUM_THREADS", "unset")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        source = tmp / "dry-run.mcap"
        # as many distinct cycles as are recorded: the paper's scenario, run on
        scenario = DEFAULT_SCENARIO.model_copy(update={"duration_s": max(DEFAULT_SCENARIO.duration_s, cycles * period)})
        run_scenario(scenario, config, None, source)
        run = read_run(source)
        metadata = dict(run.metadata, version=__version__)
        records = _daemon_cycles(run, cycles, period)
        print(f"qtsd bench --recorder: {cycles} daemon cycle records from a dry run of the paper's scenario, "
              f"period {period:g} s; OPENBLAS_NUM_THREADS={threads}; load average {os.getloadavg()[0]:.2f}")
        open_size = packed_size = 0
        for fsync, compact in ((False, False), (True, True)):
            settings = RecorderSection(directory=str(tmp), fsync=fsync, compact=compact)
            per_cycle, per_message, rotations, size = _record_daemon(tmp / f"daemon-{fsync}", records, settings,
                                                                     metadata)
            print(f"daemon recording, fsync {'on ' if fsync else 'off'}: a message (write) {_stats(per_message)}; "
                  f"a cycle (write + commit) {_stats(per_cycle)}; the {len(rotations)} cycles that rotated "
                  f"{'and started a compaction ' if compact else ''}took at most {max(rotations, default=0)*1e3:.1f} ms")
            open_size, packed_size = (size, packed_size) if not compact else (open_size, size)
            if compact:
                compacted = sorted((tmp / f"daemon-{fsync}").glob("run-*/*.mcap"))
        print(f"calls per recorded daemon cycle (write + commit): {_daemon_calls(tmp, records[:500], metadata):.1f}; "
              f"a message's parts (medians): {_message_parts(records)}")
        interval = config.recorder.rotate_interval_s
        per_day = ((DAY_S - interval) * packed_size + interval * open_size) / cycles / period
        print(f"log size: {open_size / cycles:.0f} B per cycle in the file being written (a chunk per cycle), "
              f"{packed_size / cycles:.0f} B once closed and compacted")
        print(f"  -> {per_day / 1e6:.1f} MB per day of operation at {period:g} s with {interval:g} s files "
              f"(goal at most 5 MB, issue 21; {open_size / cycles * DAY_S / period / 1e6:.1f} MB without compaction)")
        if compacted:
            print_bytes_per_field(max(compacted, key=lambda f: f.stat().st_size))
        dry, dry_calls = _record_dry_run(tmp / "dry.mcap", run, metadata)
        print(f"dry-run recording (cycle + plant, commit every {DRY_RUN_COMMIT_CYCLES} cycles): {_stats(dry)} a cycle, "
              f"{dry_calls:.1f} calls a cycle, {(tmp / 'dry.mcap').stat().st_size / len(run.cycles):.0f} B per cycle")
        speeds = []
        short = read_run(source)
        for _ in range(3):
            speeds.append(replay(short).cycles_per_s)
        print(f"replay ({len(short.cycles)} cycles, read + controller): median {np.median(speeds):,.0f} cycles/s, "
              f"{np.median(speeds) * period:,.0f}x real time")
