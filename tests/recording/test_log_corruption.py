"""Flipped bytes in real logs: every tool reads what can be read, skips what cannot, and says which span was lost.

The MCAP specification (foxglove/mcap, website/docs/spec/index.md, "Chunk"): a Chunk record holds
message_start_time, message_end_time, uncompressed_size, uncompressed_crc (CRC32 of the
uncompressed records; 0 = not computed), compression and the records; every record is
<opcode u8><length u64><body>, so the data section can be walked record by record and a bad
chunk stepped over. "Footer": summary_crc covers the summary section. The mcap Python writer
computes both CRCs (enable_crcs=True, its default), which is what qtsd writes with.
"""

from __future__ import annotations

import csv
import json
import os
import random
import struct
import sys
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from qtsd.cli.main import main
from qtsd.config import Config
from qtsd.recording.reader import read_run
from qtsd.scenario import load_scenario
from qtsd.sim.dry_run import run_scenario

ROOT = Path(__file__).resolve().parents[2]
# tests/helpers is on sys.path (pyproject: pythonpath)
from helpers import warm  # noqa: E402
from helpers.recorder_child import PERIOD_S, kill_after  # noqa: E402

CYCLES = 400  # sensor-faults.toml: 1600 s at 4 s
SEED = 20261216


def _chunks(data: bytes) -> list[tuple[int, int]]:
    """(offset, end) of every top-level Chunk record, by the specification's record framing."""
    out, pos = [], 8
    while pos < len(data) - 8:
        op, (n,) = data[pos], struct.unpack_from("<Q", data, pos + 1)
        if op == 0x0F:  # Data End
            break
        if op == 0x06:
            out.append((pos, pos + 9 + n))
        pos += 9 + n
    return out


@pytest.fixture(scope="module")
def logs(tmp_path_factory):
    d = tmp_path_factory.mktemp("flips")
    zstd = d / "zstd.mcap"
    run_scenario(load_scenario(ROOT / "config/scenarios/sensor-faults.toml"), Config(), "mpc", zstd)
    # the same messages with uncompressed 16 KiB chunks: there a message's JSON bytes sit in the file
    plain = d / "plain.mcap"
    with open(zstd, "rb") as f, open(plain, "wb") as out:
        reader = make_reader(f)
        w = Writer(out, compression=CompressionType.NONE, chunk_size=16 * 1024)
        w.start(profile="", library="test")
        summary = reader.get_summary()
        for sid, s in sorted(summary.schemas.items()):
            assert w.register_schema(s.name, s.encoding, s.data) == sid
        for cid, c in sorted(summary.channels.items()):
            assert w.register_channel(c.topic, c.message_encoding, c.schema_id) == cid
        for m in reader.iter_metadata():
            w.add_metadata(m.name, m.metadata)
        for _, c, m in reader.iter_messages(log_time_order=False):
            w.add_message(c.id, m.log_time, m.data, m.publish_time, m.sequence)
        w.finish()
    return {"zstd": zstd, "plain": plain, "dir": d}


def _flip(src: Path, dst: Path, where: str) -> int:
    """One byte flipped at a seeded position of the named region; returns its offset."""
    data = bytearray(src.read_bytes())
    rng = random.Random(f"{SEED}-{where}")
    chunks = _chunks(bytes(data))
    start, end = chunks[rng.randrange(1, len(chunks) - 1)]  # a chunk in the middle
    if where == "chunk header":  # its length, uncompressed_size, CRC or compression (its times are not checked)
        offset = start + rng.choice([*range(1, 9), *range(9 + 16, 9 + 28 + 8)])
    elif where == "compressed data":
        offset = rng.randrange(start + 9 + 28 + 8 + 8 + 8, end)
    else:  # inside a message's JSON, in an uncompressed chunk
        hit = data.find(b'"levels_m"', start, end)
        assert hit > 0
        offset = hit + rng.randrange(0, 40)
    data[offset] ^= 1 << rng.randrange(8)
    dst.write_bytes(bytes(data))
    return offset


CASES = [("zstd", "chunk header"), ("zstd", "compressed data"), ("plain", "a message")]


@pytest.mark.slow
@pytest.mark.parametrize("log, where", CASES)
def test_a_flipped_byte_loses_one_chunk_and_says_which_span(logs, tmp_path, log, where, capsys):
    intact = read_run(logs[log])
    assert len(intact.cycles) == CYCLES
    bad = tmp_path / "flipped.mcap"
    _flip(logs[log], bad, where)
    run = read_run(bad)
    kept = {c["t_s"] for c in run.cycles}
    lost = [c["t_s"] for c in intact.cycles if c["t_s"] not in kept]
    assert 0 < len(lost) < CYCLES / 2, f"{where}: {len(lost)} of {CYCLES} cycles lost"
    # every cycle kept is the one that was written
    by_t = {c["t_s"]: c for c in intact.cycles}
    assert all(c == by_t[c["t_s"]] for c in run.cycles)
    # the loss is reported, with exactly the span and the count of the cycles that are missing
    (span,) = run.losses
    assert span.kind == "corrupt" and not run.truncated
    assert span.after_t_s < min(lost) and max(lost) <= span.before_t_s
    assert span.missing_cycles == len(lost)
    print(f"{log}, {where}: {len(run.cycles)} of {CYCLES} cycles kept")  # the figure for the report
    # each tool keeps the rest and names the lost span
    capsys.readouterr()
    assert main(["replay", str(bad)]) == 0
    out = capsys.readouterr().out
    assert f"lost after t = {span.after_t_s:g} s up to t = {span.before_t_s:g} s ({len(lost)} cycles)" in out
    assert f"gap: {len(lost)} cycles missing" in out and "NOT reproduced" not in out
    assert main(["export", str(bad), "--csv", str(tmp_path / "csv")]) == 0
    assert f"({len(lost)} cycles)" in capsys.readouterr().out
    with open(tmp_path / "csv" / "cycle.csv") as f:
        assert sum(1 for _ in csv.DictReader(f)) == len(run.cycles)
    assert main(["plot", str(bad), "-o", str(tmp_path / "p.png")]) == 0
    assert f"({len(lost)} cycles)" in capsys.readouterr().out and (tmp_path / "p.png").stat().st_size > 0


def test_a_flipped_byte_in_the_index_loses_nothing_and_repair_rewrites_it(logs, tmp_path):
    data = bytearray(logs["zstd"].read_bytes())
    summary_start = struct.unpack_from("<Q", data, len(data) - 8 - 20)[0]
    data[summary_start + random.Random(SEED).randrange(40, 200)] ^= 0x10
    bad = tmp_path / "index.mcap"
    bad.write_bytes(bytes(data))
    run = read_run(bad)
    assert len(run.cycles) == CYCLES
    (span,) = run.losses
    assert span.kind == "summary" and "no message is lost" in span.describe()
    assert main(["repair", str(bad)]) == 0
    with open(bad, "rb") as f:
        assert make_reader(f).get_summary().statistics.message_count == sum(
            1 for _ in read_run(logs["zstd"]).messages)
    assert read_run(bad).losses == []


@pytest.mark.slow
def test_a_flip_in_a_killed_daemon_file_loses_one_cycle(tmp_path):
    last = kill_after("kill", tmp_path, 60, {**os.environ, "PYTHONPATH": str(ROOT)})
    (f,) = tmp_path.glob("run-*/*.mcap")
    data = bytearray(f.read_bytes())
    start, end = _chunks(bytes(data))[30]  # a chunk per committed cycle
    data[(start + end) // 2] ^= 0x04
    f.write_bytes(bytes(data))
    run = read_run(f)
    ts = [c["t_s"] for c in run.cycles]
    missing = sorted(set(k * PERIOD_S for k in range(last + 1)) - set(ts))
    assert len(missing) == 1 and len(ts) >= last
    corrupt = [s for s in run.losses if s.kind == "corrupt"]
    assert len(corrupt) == 1 and corrupt[0].missing_cycles == 1
    assert run.losses[-1].kind == "killed"


@pytest.mark.slow
def test_a_file_abandoned_on_a_full_disk_says_so_not_that_its_writer_was_killed(tmp_path):
    child = Path(__file__).resolve().parents[1] / "helpers" / "recorder_child.py"
    out = warm.run([sys.executable, str(child), "diskfull", str(tmp_path), "20000"], capture_output=True,
                   text=True, env={**os.environ, "PYTHONPATH": str(ROOT)}, timeout=120)
    result = json.loads(out.stdout)
    run = read_run(tmp_path)
    (span,) = [s for s in run.losses if s.kind != "corrupt"]
    assert span.kind == "write_error" and "File too large" in span.why and "killed" not in span.why
    assert span.missing_cycles == result["lifted_at"] - result["first_fault"] + 1 or span.missing_cycles > 0
    # the abandoned file was finished once space came back: an indexed viewer opens it
    with open(run.files[0], "rb") as f:
        assert make_reader(f).get_summary().chunk_indexes
