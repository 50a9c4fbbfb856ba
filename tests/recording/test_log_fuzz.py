"""Fuzzed logs: real logs with bytes flipped, cut and spliced, and crafted messages. No tool may show a
traceback; a log a tool refuses is one line on stderr and exit status 2 (qtsd/cli/main.py's contract).

Fixed seed, so every case is the same on every run; a few hundred cases in about half a minute.
"""

from __future__ import annotations

import json
import os
import random
import traceback
from pathlib import Path

import pytest
from mcap.writer import CompressionType, Writer

from qtsd.cli.main import main
from qtsd.config import Config
from qtsd.recording.writer import TOPICS
from qtsd.scenario import load_scenario
from qtsd.sim.dry_run import run_scenario

ROOT = Path(__file__).resolve().parents[2]
SEED = 1216
SCENARIO = """duration_s = 200.0
seed = 3
[[setpoint]]
at_s = 0.0
h2_m = 0.1
h4_m = 0.08
[[event]]
at_s = 100.0
kind = "sensor_open"
channel = 2
duration_s = 20.0
"""


@pytest.fixture(autouse=True)
def one_parser(monkeypatch):
    """Build the CLI's parser once (0.1 s each): main() is otherwise the same."""
    import functools

    from qtsd.cli import main as cli

    monkeypatch.setattr(cli, "build_parser", functools.lru_cache(maxsize=None)(cli.build_parser))


@pytest.fixture(scope="module")
def real_log(tmp_path_factory):
    d = tmp_path_factory.mktemp("fuzz")
    (d / "s.toml").write_text(SCENARIO)
    log = d / "real.mcap"
    run_scenario(load_scenario(d / "s.toml"), Config(), "mpc", log)
    return log


def _run_tool(argv, capsys) -> tuple[int, str]:
    """The CLI in this process; an exception that escapes main() is the traceback a user would see."""
    try:
        status = main([str(a) for a in argv])
    except SystemExit as e:  # argparse
        status = e.code
    except BaseException:  # noqa: BLE001
        pytest.fail(f"qtsd {' '.join(map(str, argv))}: a traceback:\n{traceback.format_exc()}")
    err = capsys.readouterr().err
    return status, err


def _check(argv, capsys, what):
    status, err = _run_tool(argv, capsys)
    assert status in (0, 1, 2), f"{what}: exit {status}"
    if status == 2:
        lines = err.strip().splitlines()
        assert len(lines) == 1 and lines[0].startswith("qtsd "), f"{what}: {err!r}"
    return status


def _mutations(data: bytes, rng: random.Random, n: int):
    """(name, bytes): flips, cuts, zeroed runs, duplicated and swapped spans of a real log."""
    for i in range(n):
        b = bytearray(data)
        kind = rng.choice(["flip", "flips", "cut", "zeros", "dup", "swap", "ff"])
        at = rng.randrange(len(b))
        if kind == "flip":
            b[at] ^= 1 << rng.randrange(8)
        elif kind == "flips":
            for _ in range(rng.randrange(2, 30)):
                b[rng.randrange(len(b))] ^= rng.randrange(1, 256)
        elif kind == "cut":
            b = b[:at]
        elif kind == "zeros":
            b[at:at + rng.randrange(1, 64)] = bytes(min(len(b) - at, 64))[:len(b[at:at + 64])]
        elif kind == "ff":
            b[at:at + 8] = b"\xff" * len(b[at:at + 8])
        elif kind == "dup":
            n_bytes = rng.randrange(1, 4096)
            b[at:at] = b[at:at + n_bytes]
        else:
            j = rng.randrange(len(b))
            lo, hi = sorted((at, j))
            w = min(256, hi - lo)
            b[lo:lo + w], b[hi - w:hi] = b[hi - w:hi], b[lo:lo + w]
        yield f"{i}:{kind}@{at}", bytes(b)


@pytest.mark.slow
def test_mutated_real_logs_never_give_a_traceback(real_log, tmp_path, capsys):
    data = real_log.read_bytes()
    rng = random.Random(SEED)
    statuses = {0: 0, 1: 0, 2: 0}
    for name, mutated in _mutations(data, rng, 200):
        log = tmp_path / "m.mcap"
        log.write_bytes(mutated)
        statuses[_check(["export", log, "--csv", tmp_path / "csv"], capsys, name)] += 1
        if rng.random() < 0.25:  # the replay runs the controller on what was read: fewer of those
            _check(["replay", log], capsys, name)
    assert statuses[0] > 0 and statuses[2] > 0  # some are read with losses, some refused
    print(f"mutated logs: {statuses}")


def _crafted_log(path: Path, cycle_bodies: list[bytes], event_bodies: list[bytes] = ()) -> None:
    """A log as qtsd writes it (schemas, channels, metadata), with these message bodies as they are."""
    with open(path, "wb") as f:
        w = Writer(f, compression=CompressionType.ZSTD)
        w.start(profile="", library="crafted")
        ids = {}
        for topic, schema in TOPICS.items():
            sid = w.register_schema(schema["title"], "jsonschema", json.dumps(schema).encode())
            ids[topic] = w.register_channel(topic, "json", sid)
        w.add_metadata("qtsd", {"version": "0", "controller": "mpc", "config": Config().model_dump_json(),
                                "scenario": "{}"})
        t = 1_800_000_000_000_000_000
        for i, body in enumerate(cycle_bodies):
            w.add_message(ids["/qtsd/cycle"], t + i * 4_000_000_000, body, t + i * 4_000_000_000)
        for i, body in enumerate(event_bodies):
            w.add_message(ids["/qtsd/event"], t + i, body, t + i)
        w.finish()


GOOD = {"t_s": 0.0, "levels_m": [0.1, 0.1, 0.1, 0.1], "setpoint_m": [0.1, 0.08], "pump_flow_m3s": [8e-6, 7e-6],
        "mode": "auto", "qp_status": "PIQP_SOLVED", "compute_s": 0.001, "estimator_levels_m": [0.1, 0.1, 0.1, 0.1],
        "controller_flows_m3s": [8e-6, 7e-6]}


def _crafted_cases(rng: random.Random):
    deep = b"[" * 100_000 + b"]" * 100_000
    yield "deep nesting", [deep]
    yield "deep object", [b'{"t_s": ' + b'{"a":' * 50_000 + b"0" + b"}" * 50_000 + b"}"]
    yield "t_s 1e300", [json.dumps({**GOOD, "t_s": 1e300}).encode()]
    yield "t_s huge int", [b'{"t_s": 1' + b"0" * 400 + b', "levels_m": [0.1,0.1,0.1,0.1], "setpoint_m": [0.1,0.1]}']
    yield "no levels", [json.dumps({k: v for k, v in GOOD.items() if k != "levels_m"}).encode()]
    yield "string levels", [json.dumps({**GOOD, "levels_m": ["a", "b", "c", "d"]}).encode()]
    yield "levels a string", [json.dumps({**GOOD, "levels_m": "0.1"}).encode()]
    yield "3 levels", [json.dumps({**GOOD, "levels_m": [0.1, 0.1, 0.1]}).encode()]
    yield "levels 1e300", [json.dumps({**GOOD, "levels_m": [1e300] * 4}).encode()]
    yield "not an object", [b"[1, 2, 3]"]
    yield "not JSON", [b"{\"t_s\": 0,"]
    yield "not UTF-8", [b"\xff\xfe\x00"]
    yield "NaN literal", [json.dumps({**GOOD, "t_s": float("nan")}).encode()]
    yield "setpoint null", [json.dumps({**GOOD, "setpoint_m": None}).encode()]
    yield "mode a number", [json.dumps({**GOOD, "mode": 3}).encode()]
    yield "previous flows wrong", [json.dumps({**GOOD, "previous_flows_m3s": {"a": 1}}).encode()]
    keys = list(GOOD)
    junk = [None, True, "x", [], {}, [None] * 4, 1e308, -1e308, 10 ** 30, [[1]] * 4, "ü" * 3]
    for i in range(120):  # random fields replaced by junk
        bodies = []
        for k in range(rng.randrange(1, 6)):
            msg = {**GOOD, "t_s": 4.0 * k}
            for _ in range(rng.randrange(1, 4)):
                msg[rng.choice(keys + ["cycle", "controller_reset", "disturbance_m", "estimate_m"])] = rng.choice(junk)
            bodies.append(json.dumps(msg).encode())
        yield f"junk {i}", bodies


@pytest.mark.slow
def test_crafted_messages_are_one_line_and_status_2_never_a_traceback(tmp_path, capsys):
    rng = random.Random(SEED)
    refused = 0
    for name, bodies in _crafted_cases(rng):
        log = tmp_path / "c.mcap"
        _crafted_log(log, bodies, [b'{"t_s": 0, "kind": 3, "detail": "x"}'] if name == "junk 7" else [])
        for argv in (["replay", log], ["export", log, "--csv", tmp_path / "csv"]):
            refused += _check(argv, capsys, name) == 2
    for name in ("deep nesting", "t_s 1e300", "no levels", "string levels"):  # the cases, by name
        log = tmp_path / "c.mcap"
        _crafted_log(log, dict(_crafted_cases(random.Random(0)))[name])
        assert _check(["replay", log], capsys, name) == 2
    assert refused > 100
    print(f"crafted: {refused} refusals")


def test_a_fifo_is_refused_not_waited_on(tmp_path, capsys):
    fifo = tmp_path / "log.mcap"
    os.mkfifo(fifo)
    for argv in (["replay", fifo], ["export", fifo, "--csv", tmp_path / "out"], ["repair", fifo]):
        status, err = _run_tool(argv, capsys)
        assert status == 2 and "not a regular file" in err and err.count("\n") == 1
