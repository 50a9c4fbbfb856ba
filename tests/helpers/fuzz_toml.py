"""Mutations of the shipped TOML files for the configuration and scenario fuzz tests, and the CLI run.

A case is the text of a file: one of config/*.toml (or config/scenarios/*.toml)
with one to three mutations: a value of the wrong type, an extreme number, NaN or
infinity (as TOML floats and as strings), deep nesting, an unknown key, a removed
key, a huge array, or damage to the text itself (random bytes, a cut, a flipped
byte, a repeated line). TOML 1.0.0 (toml.io/en/v1.0.0) is the grammar written here:
`nan`, `inf` and `-inf` are its float spellings, basic strings take JSON's escapes.
"""

from __future__ import annotations

import contextlib
import copy
import io
import json
import math
import random
import tomllib
import traceback
from pathlib import Path

from qtsd.cli.main import main

ROOT = Path(__file__).resolve().parents[2]

WRONG_TYPES = ["4", "yes", "nan", "inf", "-inf", "", True, False, [], {}, {"a": 1}, [1, "x"], "0x10"]
EXTREME_NUMBERS = [0, -0.0, 1, -1, 0.1, 3600, 3601, 1e7, 1e-9, 1e-320, 5e-324, 1e300, -1e300, 1e308, -1e308,
                   2**63 - 1, -2**63, math.nan, math.inf, -math.inf]


class Nested:
    """``value`` inside ``depth`` arrays, written without recursion (3000 levels is the point)."""

    def __init__(self, value, depth: int):
        self.value, self.depth = value, depth


def toml_value(v) -> str:
    if isinstance(v, Nested):
        return "[" * v.depth + toml_value(v.value) + "]" * v.depth
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        if math.isnan(v):
            return "nan"
        if math.isinf(v):
            return "inf" if v > 0 else "-inf"
        return repr(v)
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, list):
        return "[" + ", ".join(toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{json.dumps(k)} = {toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(type(v))


def to_toml(data: dict) -> str:
    """Top-level keys, then a [table] per dict and an [[array of tables]] per list of dicts."""
    lines, tables = [], []
    for k, v in data.items():
        if isinstance(v, dict):
            tables.append(f"[{json.dumps(k)}]")
            tables += [f"{json.dumps(kk)} = {toml_value(vv)}" for kk, vv in v.items()]
        elif isinstance(v, list) and v and all(isinstance(x, dict) for x in v):
            for item in v:
                tables.append(f"[[{json.dumps(k)}]]")
                tables += [f"{json.dumps(kk)} = {toml_value(vv)}" for kk, vv in item.items()]
        else:
            lines.append(f"{json.dumps(k)} = {toml_value(v)}")
    return "\n".join(lines + tables) + "\n"


def _leaves(node, path=()):
    """Every (container, key) that holds a value, walking tables, arrays of tables and arrays."""
    items = node.items() if isinstance(node, dict) else enumerate(node)
    for k, v in items:
        yield node, k
        if isinstance(v, (dict, list)):
            yield from _leaves(v, path + (k,))


def _tables(node):
    yield node
    for v in node.values():
        if isinstance(v, dict):
            yield from _tables(v)
        elif isinstance(v, list):
            yield from (x for x in v if isinstance(x, dict))


def _new_value(rng: random.Random, old):
    roll = rng.random()
    if roll < 0.3:
        return rng.choice(WRONG_TYPES)
    if roll < 0.6:
        return rng.choice(EXTREME_NUMBERS)
    if roll < 0.75 and isinstance(old, (int, float)) and not isinstance(old, bool):
        return old * rng.choice([1e-6, 0.5, 0.99, 1.01, 2, 1e6, -1])
    if roll < 0.85:
        return [old] * rng.choice([3, 300, 1500])  # a huge array (the file-size limit is its own test)
    return Nested(old if not isinstance(old, Nested) else 1, rng.choice([2, 17, 40, 3000]))  # deep nesting


def mutate_data(rng: random.Random, data: dict) -> None:
    roll = rng.random()
    if roll < 0.7:
        spots = list(_leaves(data))
        if spots:
            node, key = rng.choice(spots)
            node[key] = _new_value(rng, node[key])
    elif roll < 0.85:
        rng.choice(list(_tables(data)))[rng.choice(["bogus_key", "period", "h2", "kind2"])] = 1
    else:
        spots = [(n, k) for n, k in _leaves(data) if isinstance(n, dict)]
        if spots:
            node, key = rng.choice(spots)
            del node[key]


def mutate_text(rng: random.Random, text: str) -> bytes:
    raw = text.encode()
    roll = rng.random()
    if roll < 0.25:
        return rng.randbytes(rng.choice([1, 64, 4096]))
    if roll < 0.5:
        return raw[: rng.randrange(len(raw) + 1)]
    if roll < 0.75:
        i = rng.randrange(len(raw))
        return raw[:i] + bytes([rng.randrange(256)]) + raw[i + 1:]
    lines = text.splitlines(keepends=True)
    i = rng.randrange(len(lines))
    return "".join(lines[: i + 1] + [lines[i]] + lines[i + 1:]).encode()


def cases(rng: random.Random, files: list[Path], n: int):
    """``n`` (description, file bytes) cases from mutations of ``files``."""
    bases = [(f, tomllib.loads(f.read_text())) for f in files]
    for k in range(n):
        path, base = rng.choice(bases)
        if rng.random() < 0.15:
            yield f"{k}: {path.name} text damage", mutate_text(rng, path.read_text())
            continue
        data = copy.deepcopy(base)
        for _ in range(rng.choice([1, 1, 2, 3])):
            mutate_data(rng, data)
        yield f"{k}: {path.name} mutated", to_toml(data).encode()


def run_cli(argv: list[str]) -> tuple[int | None, str, str, str | None]:
    """``qtsd.cli.main(argv)`` in this process: (status, stdout, stderr, traceback of an escaped exception)."""
    out, err = io.StringIO(), io.StringIO()
    status, escaped = None, None
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            status = main(argv)
        except SystemExit as e:
            status = e.code
        except BaseException:  # noqa: BLE001 - exactly what the fuzz test looks for
            escaped = traceback.format_exc()
    return status, out.getvalue(), err.getvalue(), escaped


def judge(what: str, status, out: str, err: str, escaped: str | None, command: str) -> str | None:
    """None when the run kept the CLI's promise (status 0 and a clean run, or status 2 and one line)."""
    if escaped is not None:
        return f"{what}: exception escaped:\n{escaped[-1500:]}"
    if "Traceback" in err:
        return f"{what}: traceback on stderr:\n{err[-1500:]}"
    if status == 0:
        return None if err == "" else f"{what}: accepted but wrote to stderr: {err[:300]!r}"
    lines = err.strip().splitlines()
    if status != 2 or len(lines) != 1 or not lines[0].startswith(f"qtsd {command}: "):
        return f"{what}: status {status}, stderr {err[:500]!r}"
    return None
