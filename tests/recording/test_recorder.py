"""The flight recorder: schemas, the official reader, SIGKILL, rotation, retention, a full disk."""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import jsonschema
import pytest
from mcap.exceptions import EndOfFile
from mcap.reader import NonSeekingReader, make_reader

from qtsd.config import Config, RecorderSection, parse_config
from qtsd.errors import ConfigError, QtsdError
from qtsd.recording.reader import read_run
from qtsd.recording.writer import TOPICS, Recorder, encode
from qtsd.recording.rotation import RETRY_S, RotatingRecorder, apply_retention
from qtsd.scenario import load_scenario
from qtsd.sim.dry_run import run_scenario

ROOT = Path(__file__).resolve().parents[2]
CHILD = Path(__file__).resolve().parents[1] / "helpers" / "recorder_child.py"
ENV = {**os.environ, "PYTHONPATH": str(ROOT)}
# tests/helpers is on sys.path (pyproject: pythonpath)
from helpers import warm  # noqa: E402
from helpers.recorder_child import PERIOD_S, cycle, kill_after, recorder  # noqa: E402


@pytest.fixture(scope="module")
def dry_run_log(tmp_path_factory):
    log = tmp_path_factory.mktemp("logs") / "faults.mcap"
    run_scenario(load_scenario(ROOT / "config/scenarios/sensor-faults.toml"), Config(), "mpc", log)
    return log


@pytest.mark.slow
def test_every_message_validates_against_its_channels_schema(dry_run_log):
    counts, validators = {}, {}
    with open(dry_run_log, "rb") as f:
        reader = make_reader(f)  # the official reader, through the summary of a closed file
        assert reader.get_summary() is not None
        for schema, channel, message in reader.iter_messages():
            assert schema.encoding == "jsonschema" and channel.message_encoding == "json"
            if channel.topic not in validators:
                s = json.loads(schema.data)
                jsonschema.Draft202012Validator.check_schema(s)
                validators[channel.topic] = jsonschema.Draft202012Validator(s)
            validators[channel.topic].validate(json.loads(message.data))
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
    assert counts["/qtsd/cycle"] == counts["/qtsd/sim/plant"] == 400  # 1600 s at 4 s
    assert counts["/qtsd/event"] >= 2


def test_the_daemons_fields_validate_and_a_wrong_one_does_not():
    schema = TOPICS["/qtsd/cycle"]
    daemon_cycle = {**cycle(3), "levels_m": [0.1, 0.12, 0.09, float("nan")], "mode": "manual",
                    "alarms": ["h2 high"], "trips": [], "start_error_s": 0.0004, "cycle_s": 0.003,
                    "overrun": False, "read_s": 0.0011, "write_s": 0.0002}
    daemon_cycle = encode("/qtsd/cycle", daemon_cycle)  # as written: the unknown h4 is left out
    assert daemon_cycle["levels_m"] == {"h1": 0.1, "h2": 0.12, "h3": 0.09}
    jsonschema.validate(daemon_cycle, schema)
    for wrong in ({"mode": "remote"}, {"alarms": "h2 high"}, {"overrun": 1.5}, {"flow": 1.0}):
        with pytest.raises(jsonschema.ValidationError):
            jsonschema.validate({**daemon_cycle, **wrong}, schema)


@pytest.mark.slow
def test_a_killed_writer_loses_at_most_the_cycle_in_progress(tmp_path):
    last = kill_after("kill", tmp_path, 40, ENV)
    assert last >= 40, "the writer never got going"
    run = read_run(tmp_path)
    assert run.truncated  # no footer: it was killed
    ts = [c["t_s"] for c in run.cycles]
    # every cycle committed before the kill is there, in order, and nothing else
    assert ts == [k * PERIOD_S for k in range(len(ts))]
    assert len(ts) >= last + 1
    # (to the 1e-12 m^3/s the log keeps of a flow: docs/log.md, "Digits and details")
    assert abs(run.cycles[last]["pump_flow_m3s"][0] - cycle(last)["pump_flow_m3s"][0]) <= 0.5e-12
    # the official mcap reader reads the killed file front to back (make_reader would seek to a
    # footer that is not there, which is why qtsd.recording.reader reads records in order)
    (file,) = run.files
    n = 0
    with open(file, "rb") as f, pytest.raises(EndOfFile):  # its word for "no footer"
        for _ in NonSeekingReader(f).iter_messages(topics=["/qtsd/cycle"], log_time_order=False):
            n += 1
    assert n == len(ts)


def test_without_commit_a_killed_run_loses_everything_the_reason_for_commit(tmp_path):
    # the default mcap writer keeps its chunk in memory: a file cut where a killed process stops
    log = tmp_path / "uncommitted.mcap"
    rec = Recorder(log, 0, {"config": Config().model_dump_json()})
    for k in range(50):
        rec.write("/qtsd/cycle", k * PERIOD_S, cycle(k))
    rec._file.flush()  # everything the process wrote reaches the file, as at a kill
    with pytest.raises(QtsdError, match="holds no cycles"):
        read_run(log)
    rec.commit()
    assert len(read_run(log).cycles) == 50


def _run_cycles(rec: RotatingRecorder, n: int) -> None:
    for k in range(n):
        rec.write("/qtsd/cycle", k * PERIOD_S, cycle(k))
        rec.commit()
    rec.close()


def test_rotation_by_interval_makes_files_that_read_as_one_run(tmp_path):
    rec = recorder(str(tmp_path), rotate_interval_s=100.0)
    _run_cycles(rec, 100)  # 0..396 s: a new file after the cycles at 100, 200 and 300 s
    assert len(rec.files) == 4
    assert [p.name for p in rec.files] == sorted(p.name for p in rec.files)  # named by start time
    run = read_run(rec.run_directory)
    assert not run.truncated and run.files == rec.files
    assert [c["t_s"] for c in run.cycles] == [k * PERIOD_S for k in range(100)]
    assert read_run(tmp_path).cycles == run.cycles  # the recorder's directory, holding one run
    for f in rec.files:  # each file stands alone: the run's metadata is in every one
        one = read_run(f)
        assert one.metadata["controller"] == "mpc" and one.config == Config()
        assert all(c["t_s"] - one.cycles[0]["t_s"] <= 100.0 for c in one.cycles)


def test_rotation_by_size(tmp_path):
    limit = 64 * 1024
    rec = recorder(str(tmp_path), rotate_size_bytes=limit)
    _run_cycles(rec, 800)  # some 300 B a cycle: over 200 kB, under the 3600 s interval
    assert len(rec.files) >= 3
    one_cycle = max(f.stat().st_size for f in rec.files) - limit
    assert all(f.stat().st_size <= limit + 4096 for f in rec.files), one_cycle  # over by at most a cycle
    assert len(read_run(rec.run_directory).cycles) == 800


@pytest.mark.slow
def test_two_runs_in_one_directory_must_be_chosen(tmp_path):
    _run_cycles(recorder(str(tmp_path)), 3)
    other = RotatingRecorder(tmp_path, RecorderSection(fsync=False), 1_900_000_000_000_000_000,
                             {"config": Config().model_dump_json()})
    _run_cycles(other, 3)
    with pytest.raises(QtsdError, match="holds 2 runs"):
        read_run(tmp_path)
    assert len(read_run(other.run_directory).cycles) == 3


def _old_file(directory: Path, stamp: str, size: int, age_s: float) -> Path:
    f = directory / f"run-{stamp}" / f"qtsd-{stamp}-0001.mcap"
    f.parent.mkdir(parents=True, exist_ok=True)
    f.write_bytes(b"\0" * size)
    t = time.time() - age_s
    os.utime(f, (t, t))
    return f


@pytest.mark.slow
def test_retention_deletes_files_past_their_age(tmp_path):
    old = _old_file(tmp_path, "20200101T000000.000Z", 1000, age_s=3 * 86400)
    young = _old_file(tmp_path, "20200102T000000.000Z", 1000, age_s=3600)
    rec = recorder(str(tmp_path), retain_age_s=86400.0)
    _run_cycles(rec, 2)
    assert not old.exists() and not old.parent.exists()  # the empty run directory goes too
    assert young.exists() and rec.files[0].exists()


@pytest.mark.slow
def test_retention_by_total_size_deletes_the_oldest_first(tmp_path):
    kib = 1024
    files = [_old_file(tmp_path, f"2020010{d}T000000.000Z", 1024 * kib, age_s=3600) for d in (1, 2, 3)]
    # 3 MiB of old logs; a 2 MiB budget must also hold the new 512 KiB file: the two oldest go
    rec = recorder(str(tmp_path), rotate_size_bytes=512 * kib, retain_total_bytes=2048 * kib)
    _run_cycles(rec, 2)
    assert [f.exists() for f in files] == [False, False, True]
    assert rec.files[0].exists()
    # and nothing goes while the budget holds
    assert apply_retention(tmp_path, 86400.0, 2048 * kib, time.time()) == []


@pytest.mark.slow
def test_a_full_disk_degrades_the_recording_and_recovers(tmp_path):
    # RLIMIT_FSIZE makes the kernel refuse writes past the limit (EFBIG): a real OSError from write()
    out = warm.run([sys.executable, str(CHILD), "diskfull", str(tmp_path), str(40 * 1024)], env=ENV,
                   capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr  # no exception ever reached the loop
    report = json.loads(out.stdout)
    faults, first, lifted = report["faults"], report["first_fault"], report["lifted_at"]
    assert first is not None and "File too large" in faults[first]
    assert all(f is not None for f in faults[first:lifted + 1])  # it says so while it lasts
    recovered = next(k for k in range(lifted, len(faults)) if faults[k] is None)
    assert recovered - lifted <= RETRY_S / PERIOD_S + 1  # retried within RETRY_S
    assert all(f is None for f in faults[recovered:])
    assert len(report["files"]) == 2  # the one that filled up and the one after it
    run = read_run(Path(report["files"][0]).parent)
    assert run.truncated  # the first file was abandoned without its footer
    ts = [c["t_s"] for c in run.cycles]
    assert ts == sorted(ts) and ts[-1] == 199 * PERIOD_S
    assert 0 < sum(t < first * PERIOD_S for t in ts) <= first  # what was committed before the fault
    assert not any(first * PERIOD_S < t <= lifted * PERIOD_S for t in ts)  # dropped, not queued
    resumed = [e for e in run.events if e["kind"] == "recording_resumed"]
    assert len(resumed) == 1 and "File too large" in resumed[0]["detail"]


def test_an_unwritable_directory_is_a_fault_not_an_exception(tmp_path):
    blocker = tmp_path / "not-a-directory"
    blocker.write_text("x")
    rec = RotatingRecorder(blocker, RecorderSection(fsync=False), 0, {"config": "{}"})
    assert rec.fault is not None and "not-a-directory" in rec.fault
    rec.write("/qtsd/cycle", 0.0, cycle(0))
    rec.commit()
    rec.close()
    assert rec.dropped_messages == 1


def test_recorder_configuration():
    c = parse_config({"recorder": {"directory": "/tmp/x", "rotate_interval_s": 600, "fsync": False}})
    assert c.recorder.rotate_interval_s == 600.0 and not c.recorder.fsync
    with pytest.raises(ConfigError, match="recorder.rotate_size_bytes"):
        parse_config({"recorder": {"rotate_size_bytes": 100}})
    with pytest.raises(ConfigError, match="must hold at least two files"):
        parse_config({"recorder": {"rotate_size_bytes": 2**30, "retain_total_bytes": 2**30}})
    with pytest.raises(ConfigError, match="unknown key `recorder.rotate_every`"):
        parse_config({"recorder": {"rotate_every": 5}})


@pytest.mark.slow
def test_closed_files_are_compacted_to_fewer_bytes_with_the_same_messages(tmp_path):
    plain = recorder(str(tmp_path / "plain"), rotate_interval_s=200.0)
    packed = recorder(str(tmp_path / "packed"), rotate_interval_s=200.0, compact=True)
    _run_cycles(plain, 120)
    _run_cycles(packed, 120)  # close() waits for the compactions
    assert len(packed.files) == len(plain.files) == 3
    assert read_run(packed.run_directory).cycles == read_run(plain.run_directory).cycles
    for f in packed.files:
        with open(f, "rb") as stream:
            assert make_reader(stream).get_summary().statistics.chunk_count == 1  # was one chunk a cycle
    size = sum(f.stat().st_size for f in packed.files)
    assert size < 0.8 * sum(f.stat().st_size for f in plain.files)
    assert not list(packed.run_directory.glob("*.compacting"))


def test_a_file_without_its_footer_is_not_compacted(tmp_path):
    from qtsd.recording.compaction import compact

    whole = tmp_path / "w.mcap"
    with Recorder(whole, 0, {"config": Config().model_dump_json()}) as rec:
        for k in range(10):
            rec.write("/qtsd/cycle", k * PERIOD_S, cycle(k))
            rec.commit()
    torn = tmp_path / "t.mcap"
    torn.write_bytes(whole.read_bytes()[:-200])
    before = torn.read_bytes()
    assert compact(torn) is False and torn.read_bytes() == before
    assert read_run(torn).truncated
    assert compact(whole) is True and not read_run(whole).truncated and len(read_run(whole).cycles) == 10


def test_a_message_json_cannot_hold_is_dropped_with_an_event_not_raised(tmp_path):
    rec = recorder(str(tmp_path))
    bad = {**cycle(0), "estimate_m": [float("inf")] * 4}  # NaN would be unknown (left out); inf is no number
    rec.write("/qtsd/cycle", 0.0, bad)
    rec.write("/qtsd/cycle", 4.0, cycle(1))
    rec.commit()
    rec.close()
    run = read_run(rec.run_directory)
    assert [c["t_s"] for c in run.cycles] == [4.0]
    assert [e["kind"] for e in run.events] == ["recording_error"] and "/qtsd/cycle" in run.events[0]["detail"]
    assert rec.fault is None


def test_a_compacted_file_holds_each_chunk_at_zstd_level_19_and_every_message_as_it_was(tmp_path):
    # mcap's Writer takes no level (it calls zstandard.compress(data)); compaction gives it one. Should a new
    # mcap stop calling it that way, the level would silently fall back to 3: this test says so. zstd's output
    # for the same input, level and library is deterministic, so each chunk must equal level 19's frame.
    import zstandard
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader

    from qtsd.recording.compaction import COMPACT_ZSTD_LEVEL, compact

    log = tmp_path / "run.mcap"
    with Recorder(log, 1_800_000_000_000_000_000, {"config": "{}"}) as rec:
        for k in range(200):
            rec.write("/qtsd/cycle", k * PERIOD_S, cycle(k))
            rec.commit()
    before = read_run(log).cycles
    assert compact(log)
    with open(log, "rb") as f:
        chunks = [r for r in StreamReader(f, emit_chunks=True).records if isinstance(r, Chunk)]
    assert COMPACT_ZSTD_LEVEL == 19 and chunks and all(c.compression == "zstd" for c in chunks)
    for c in chunks:
        assert c.data == zstandard.compress(zstandard.decompress(c.data, c.uncompressed_size), 19)
    assert read_run(log).cycles == before
