"""The log page's "Reading logs in code" (docs/log.md; the README's before the docs site) holds: its
example runs as written, and .cycles, .events and .plant are lists of dicts, one per message, checked against the official mcap reader's messages."""

from __future__ import annotations

import json
import math
import re
import subprocess
import sys
from pathlib import Path

import pytest

from mcap.reader import make_reader
from helpers import warm

ROOT = Path(__file__).resolve().parents[2]


def _section() -> str:
    return (ROOT / "docs" / "log.md").read_text().split("**Reading logs in code.**", 1)[1].split("\n## ", 1)[0]


def _example() -> str:
    section = _section()
    block = re.search(r"\n\n((?:    .*\n|\n)+)", section).group(1)
    return "\n".join(line[4:] for line in block.splitlines())


@pytest.mark.slow
def test_the_readme_s_example_reads_lists_of_dicts_one_per_message(tmp_path):
    drill = ROOT / "config" / "scenarios" / "fault-drill.toml"
    env = {"PYTHONPATH": str(ROOT), "PATH": "/usr/bin:/bin"}
    done = warm.run([sys.executable, "-m", "qtsd.cli", "sim", str(drill), "--log", str(tmp_path / "drill.mcap")],
                          env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    ran = subprocess.run([sys.executable, "-c", _example()], env=env, cwd=tmp_path, capture_output=True, text=True,
                         timeout=120)
    assert ran.returncode == 0, ran.stderr
    raw: dict[str, list[dict]] = {}
    with open(tmp_path / "drill.mcap", "rb") as f:
        for _, channel, message in make_reader(f).iter_messages(log_time_order=True):
            raw.setdefault(channel.topic, []).append(json.loads(message.data))
    cycles = raw["/qtsd/cycle"]
    last_h2 = cycles[-1]["levels_m"]["h2"]  # the log's form 2: a level per tank by name (docs/log.md)
    trips = sum(e["kind"] == "trip" for e in raw["/qtsd/event"])
    assert ran.stdout.strip() == f"{len(cycles)} cycles; h2 at the end {last_h2!r} m; {trips} trips"

    from qtsd.recording.reader import read_run

    run = read_run(tmp_path / "drill.mcap")
    for name, topic in (("cycles", "/qtsd/cycle"), ("events", "/qtsd/event"), ("plant", "/qtsd/sim/plant")):
        got = getattr(run, name)
        assert isinstance(got, list) and all(isinstance(m, dict) for m in got), name
        assert len(got) == len(raw[topic]) and [m["t_s"] for m in got] == [m["t_s"] for m in raw[topic]], name
    # NaN where the log has no value (the drill's open h2 transmitter), None for no fault
    failed = [k for k, c in enumerate(cycles) if c["levels_m"].get("h2") is None]  # left out of the log
    assert failed and all(math.isnan(run.cycles[k]["levels_m"][1]) for k in failed)
    assert any(c["fault"] is None for c in run.cycles)
    # and the sentence says so (it said "dicts of lists", and a reader indexed run.cycles["levels_m"])
    assert "each a list of dicts, one dict per message" in " ".join(_section().split())
