"""What docs/log.md says of a log's container and of its events and metadata is what a real log holds: read back
with the mcap library (the MCAP specification's records: Schema encoding, Channel message encoding, Chunk
compression, Metadata), not with qtsd's own reader where the page speaks of the file itself."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from mcap.reader import make_reader

from qtsd.config import Config, RecorderSection
from qtsd.recording.reader import read_run
from qtsd.scenario import load_scenario
from qtsd.sim.dry_run import run_scenario

ROOT = Path(__file__).resolve().parents[2]
PAGE = re.sub(r"\s+", " ", (ROOT / "docs" / "log.md").read_text())


@pytest.fixture(scope="module")
def drill_log(tmp_path_factory) -> Path:
    """The fault drill (30 min of plant time, 450 cycles: sensor, DAQ and pump faults, alarms, trips), dry run."""
    log = tmp_path_factory.mktemp("log-page") / "drill.mcap"
    run_scenario(load_scenario(ROOT / "config" / "scenarios" / "fault-drill.toml"), Config(), log_path=log)
    return log


def _event_kinds_on_the_page() -> set[str]:
    listed = PAGE[PAGE.index("- `/qtsd/event`: "):PAGE.index("Each event has `t_s`, `kind` and `detail`")]
    return set(re.findall(r"`([a-z_]+)`", listed))


def test_the_file_is_mcap_with_zstd_chunks_json_messages_and_json_schemas(drill_log):
    """"The log is MCAP with zstd chunks and JSON messages. Each channel carries a JSON Schema (encoding
    `jsonschema`)." and "The messages carry no Foxglove `timestamp` field"."""
    with open(drill_log, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary.chunk_indexes and {c.compression for c in summary.chunk_indexes} == {"zstd"}
        assert {c.message_encoding for c in summary.channels.values()} == {"json"}
        assert {s.encoding for s in summary.schemas.values()} == {"jsonschema"}
        decoded = [(channel.topic, message.data) for _, channel, message in reader.iter_messages()]
    assert {topic for topic, _ in decoded} >= {"/qtsd/cycle", "/qtsd/event", "/qtsd/sim/plant"}
    assert not any(b'"timestamp"' in data for _, data in decoded)


def test_a_dry_run_commits_every_75_cycles(drill_log):
    """"A dry run commits every 75 cycles instead": each chunk of the file (a commit closes one) holds at most 75
    cycles, so the drill's 450 cycles are in 6 chunks, not 450 (the stop's event may close one more)."""
    with open(drill_log, "rb") as f:
        reader = make_reader(f)
        chunks = reader.get_summary().chunk_indexes
        cycle_times = [m.log_time for _, c, m in reader.iter_messages(topics=["/qtsd/cycle"])]
    assert len(cycle_times) == 450
    per_chunk = [sum(c.message_start_time <= t <= c.message_end_time for t in cycle_times) for c in chunks]
    assert sum(per_chunk) == 450 and max(per_chunk) == 75 and sum(n > 0 for n in per_chunk) == 6, per_chunk


def test_every_event_kind_the_drill_logs_is_on_the_page(drill_log):
    """"`/qtsd/event`: `start`, `stop`, each scenario event when it takes effect, `fault` / `fault_cleared`, `alarm`
    [...]": every kind the fault drill's log holds is one the page names, or one of the scenario's event kinds."""
    run = read_run(drill_log)
    scenario_kinds = {e.kind for e in load_scenario(ROOT / "config" / "scenarios" / "fault-drill.toml").event}
    seen = {e["kind"] for e in run.events}
    assert {"start", "stop", "fault", "fault_cleared", "alarm", "alarm_cleared"} <= seen  # the drill has them
    assert seen - scenario_kinds <= _event_kinds_on_the_page(), seen - scenario_kinds - _event_kinds_on_the_page()


def test_the_metadata_is_what_the_page_lists(drill_log):
    """"The metadata record `qtsd`: `version`, `controller`, `config` (the resolved configuration), `scenario`, as
    JSON text, and `log_format` (`2` [...])"."""
    import json

    import qtsd

    with open(drill_log, "rb") as f:
        records = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    assert set(records) == {"qtsd"}
    meta = records["qtsd"]
    assert set(meta) == {"version", "controller", "config", "scenario", "log_format"}
    assert meta["version"] == qtsd.__version__ and meta["controller"] == "mpc" and meta["log_format"] == "2"
    assert json.loads(meta["config"]) == Config().model_dump(mode="json")
    assert json.loads(meta["scenario"])["duration_s"] == 1800.0


@pytest.mark.slow  # closing a daemon's file starts its compaction, a child process
def test_the_daemon_s_files_also_carry_which_run_and_part_they_are(tmp_path):
    """"The daemon's files also carry `qtsd.file`: `run_start_utc` and `part`." (the daemon's recorder, as
    `qtsd run --log-dir` writes its files: `DIRECTORY/run-<UTC run start>/qtsd-<UTC file start>-<part>.mcap`)."""
    from qtsd.recording.rotation import RotatingRecorder

    rec = RotatingRecorder(tmp_path, RecorderSection(fsync=False), 1_800_000_000_000_000_000, {"config": "{}"})
    rec.close()
    (daemon_file,) = rec.files
    with open(daemon_file, "rb") as f:
        records = {m.name: m.metadata for m in make_reader(f).iter_metadata()}
    assert set(records["qtsd.file"]) == {"run_start_utc", "part"}
    start, part = records["qtsd.file"]["run_start_utc"], records["qtsd.file"]["part"]
    assert daemon_file.parent.name == f"run-{start}" and daemon_file.name.endswith(f"-{int(part):04d}.mcap") and part == "1"


def test_the_layout_draws_points_where_a_series_can_have_a_gap_and_lines_where_it_cannot(drill_log):
    """"A plot has no point there. A line would join the points around the gap, so the layout draws every cycle
    series that can have one as points (the setpoints and the simulated truth, always known, stay lines)." The
    layout's plot paths (Foxglove's Plot panel: `showLine` false draws points only), and the drill's raw messages,
    where a failed sensor's level is a key left out of `levels_m`."""
    import json

    layout = json.loads((ROOT / "config" / "foxglove" / "qtsd-layout.json").read_text())
    paths = [p for cfg in layout["configById"].values() for p in cfg.get("paths", []) if p["value"].startswith("/")]
    assert paths
    for p in paths:
        always_known = p["value"].startswith(("/qtsd/cycle.setpoint_m.", "/qtsd/sim/plant."))
        assert p["showLine"] is always_known, p
    with open(drill_log, "rb") as f:
        levels = [json.loads(m.data)["levels_m"] for _, _, m in make_reader(f).iter_messages(topics=["/qtsd/cycle"])]
    assert any(len(v) < 4 for v in levels) and all(set(v) <= {"h1", "h2", "h3", "h4"} for v in levels)


def test_fsync_is_the_default_the_page_says_and_its_test_is_the_one_it_names():
    """"with `recorder.fsync` (the default) each commit ends with fsync(2) of the file ...
    (tests/recording/test_fsync.py)"."""
    assert "with `recorder.fsync` (the default) each commit ends with fsync(2) of the file" in PAGE
    assert RecorderSection().fsync is True
    assert "(tests/recording/test_fsync.py)" in PAGE and (ROOT / "tests" / "recording" / "test_fsync.py").exists()
