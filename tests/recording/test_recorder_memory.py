"""The recorder's memory does not grow with its chunks (its summary is mcap Writer's: tests/recording/test_mcap_writer.py).

The daemon closes a chunk every cycle. mcap's Writer (1.6) kept an index object per chunk until the file
closed, about 570 B each: a `qtsd run --log FILE` of 100 h at 4 s (90,000 cycles) grew by 50 MB
(issue 21). The Chunk Index fields are those of the MCAP specification's "Chunk Index (op=0x08)"
(github:foxglove/mcap, website/docs/spec/index.md); the reference for the bytes is mcap's own Writer,
given the same records without qtsd.recording.summary, and the reference reader is mcap's.
"""

from __future__ import annotations

import gc
import time
import tracemalloc
from pathlib import Path

from mcap.reader import make_reader

from qtsd.recording.reader import read_run
from qtsd.recording.writer import Recorder
from helpers.recorder_child import cycle


def test_a_recorder_that_commits_every_cycle_keeps_no_memory_per_cycle(tmp_path):
    rec = Recorder(tmp_path / "run.mcap", time.time_ns(), {"config": "{}"})
    for k in range(200):  # warm: the encoders, the zstd module, the first chunk's schemas
        rec.write("/qtsd/cycle", k * 4.0, cycle(k))
        rec.commit()
    gc.collect()
    tracemalloc.start()
    try:
        before = tracemalloc.take_snapshot()
        for k in range(200, 3200):
            rec.write("/qtsd/cycle", k * 4.0, cycle(k))
            rec.commit()
        gc.collect()
        grown = sum(d.size_diff for d in tracemalloc.take_snapshot().compare_to(before, "filename"))
    finally:
        tracemalloc.stop()
    rec.close()
    # mcap's Writer alone kept ~570 B a chunk (its ChunkIndex): 1.7 MB over these 3,000 cycles
    assert grown / 3000 < 10, f"{grown / 3000:.0f} B a cycle kept in memory"
    run = read_run(tmp_path / "run.mcap")
    assert [c["t_s"] for c in run.cycles] == [k * 4.0 for k in range(3200)] and not run.losses
    with (tmp_path / "run.mcap").open("rb") as f:
        assert len(make_reader(f).get_summary().chunk_indexes) == 3200  # a chunk a cycle, each in the summary


def test_a_recorder_writing_to_a_device_keeps_its_indexes_as_mcap_does(tmp_path):
    """/dev/null reads nothing back: there the writer keeps its chunk indexes in memory, and close still works."""
    rec = Recorder(Path("/dev/null"), time.time_ns(), {"config": "{}"})
    for k in range(3):
        rec.write("/qtsd/cycle", k * 4.0, cycle(k))
        rec.commit()
    rec.close()


def test_the_recorders_rounding_without_a_call_is_pythons_round_to_the_bit():
    """qtsd.recording.writer rounds a field's value by adding and taking away 1.5 * 2**52 (IEEE 754
    round-to-nearest-even, where doubles are the integers): it must give round(x * 10**d) / 10**d, ties,
    negatives and zeros included, in the messages as written; a value too large to hold a digit below the
    last place kept (2**51 / 10**d and up, where round would overflow at 1e300) is logged as it is."""
    import random

    from qtsd.recording.writer import encode_cycle

    rng = random.Random(21)
    values = [0.0, -0.0, 0.5e-10, -0.5e-10, 1.5e-10, 2.5e-10, 2.0 ** 51 / 1e10, -(2.0 ** 51) / 1e10, 1e300, -1e300,
              5e-324, 0.14, 9.30181370173225e-06]
    values += [rng.uniform(-1, 1) * 10.0 ** rng.randint(-15, 20) for _ in range(20000)]
    for k in range(0, len(values), 4):
        four = (values[k:k + 4] + [0.25] * 4)[:4]
        message, _ = encode_cycle({"t_s": 0.0, "estimate_m": four, "controller_flows_m3s": four[:2],
                                   "compute_s": four[0]}, detail_too=False)
        assert list(message["estimate_m"].values()) == [_rounded(v, 10) for v in four]
        assert list(message["controller_flows_m3s"].values()) == [_rounded(v, 12) for v in four[:2]]
        assert message["compute_s"] == _rounded(four[0], 6)


def _rounded(v: float, places: int) -> float:
    return v if abs(v) >= 2.0 ** 51 / 10 ** places else round(v * 10 ** places) / 10 ** places
