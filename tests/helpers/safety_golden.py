"""The safety layer's golden calls: what a tree's SafetyLayer was asked in fault scenarios, and what it answered.

Regenerate the files of tests/data/safety-golden/ from a tree (its ``qtsd`` importable from TREE):

    git -C /work/main archive e3d6390 qtsd drivers config | tar -x -C /tmp/golden-old
    .venv/bin/python tests/helpers/safety_golden.py /tmp/golden-old --commit e3d6390

Each scenario is dry-run (qtsd.sim.dry_run.run_scenario, the MPC, the default configuration) with every
SafetyLayer method the cycle calls (CALLED, as `qtsd bench --safety` records them) wrapped: the wrapper
keeps what the layer was given (a copy taken before the call), its answer, and the layer's state the cycle
reads afterwards (``restarted``, the active alarms with their details, the unacknowledged ones, the trips).
One gzipped JSON line a call; the first line of a file is its header (commit, scenario, the configuration
each layer was built with). Floats go through JSON as Python's repr, which gives back the same double
(NaN and Infinity as Python's json writes them), so the replay can compare them exactly.

The encoding and the replay (``replay``) are shared with tests/safety/test_golden_decisions.py.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import enum
import gzip
import importlib
import json
import sys
import warnings
from pathlib import Path

CALLED = ("screen", "track_blind", "settle", "decide", "set_alarm", "take_events", "forget_levels")
GOLDEN = Path(__file__).resolve().parents[1] / "data" / "safety-golden"
# the fault scenarios, each -> the duration to record (s), None: its full length (all seven are short
# enough: 55-151 kB gzipped, 20,465 calls in all)
SCENARIOS = {"blind-every-channel": None, "blind-t2-t4": None, "fault-drill": None, "sensor-faults": None,
             "leak-and-valve": None, "wrong-gain-sign": None, "t4-valve-opened": None}


# -- encoding: every value the cycle hands the layer, tagged so the replay gives back the same types ----------

def encode(value):
    """``value`` as JSON-able data that ``decode`` turns back into an equal value of the same type."""
    if value is None or isinstance(value, (bool, int, float, str)) and not isinstance(value, enum.Enum):
        return value
    if isinstance(value, enum.Enum):
        return {"enum": _name(type(value)), "v": value.value}
    if isinstance(value, tuple):
        return {"t": [encode(v) for v in value]}
    if isinstance(value, list):
        return [encode(v) for v in value]
    if isinstance(value, dict):
        return {"d": [[encode(k), encode(v)] for k, v in value.items()]}
    if isinstance(value, (set, frozenset)):
        return {"set": sorted((encode(v) for v in value), key=json.dumps)}
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {"dc": _name(type(value)),
                "f": {f.name: encode(getattr(value, f.name)) for f in dataclasses.fields(value)}}
    np = sys.modules.get("numpy")
    if np is not None and isinstance(value, np.ndarray):
        return {"nd": [encode(v) for v in value.tolist()], "dtype": str(value.dtype)}
    if np is not None and isinstance(value, np.generic):
        return {"np": type(value).__name__, "v": value.item()}
    raise TypeError(f"safety_golden cannot encode a {type(value).__name__}: {value!r}")


def decode(data):
    """The value ``encode`` made ``data`` of (types imported from the qtsd that is imported now)."""
    if isinstance(data, list):
        return [decode(v) for v in data]
    if not isinstance(data, dict):
        return data
    if "t" in data:
        return tuple(decode(v) for v in data["t"])
    if "d" in data:
        return {decode(k): decode(v) for k, v in data["d"]}
    if "set" in data:
        return {decode(v) for v in data["set"]}
    if "enum" in data:
        return _type(data["enum"])(data["v"])
    if "dc" in data:
        return _type(data["dc"])(**{k: decode(v) for k, v in data["f"].items()})
    import numpy as np
    if "nd" in data:
        return np.array(decode(data["nd"]), dtype=data["dtype"])
    if "np" in data:
        return getattr(np, data["np"])(data["v"])
    raise ValueError(f"safety_golden cannot decode {data!r}")


def _name(cls) -> str:
    return f"{cls.__module__}:{cls.__qualname__}"


def _type(name: str):
    module, qualname = name.split(":")
    return getattr(importlib.import_module(module), qualname)


def as_line(data) -> str:
    """One canonical JSON line: equal lines mean equal values, floats to the last bit (repr round-trips)."""
    return json.dumps(data, separators=(",", ":"), allow_nan=True)


def state_after(layer) -> dict:
    """What the cycle and the operator read of the layer between its calls (qtsd.runtime.cycle: read, write;
    ``last_levels_m`` is what decide is handed, the blind bounds are what the blind alarms report), each as
    plain floats and lists so that a container's type is not a difference."""
    return {"restarted": encode(tuple(layer.restarted)), "alarms": encode(dict(sorted(layer.alarms.items()))),
            "unacknowledged": encode(layer.register.unacknowledged()), "trips": sorted(layer.trips),
            "last_levels_m": _floats(layer.last_levels_m), "measured_m": _floats(layer.measured_m),
            "blind_bound_m": _floats(layer.blind.bound_m)}


def _floats(levels):
    return None if levels is None else [None if h is None else float(h) for h in levels]


# -- recording ------------------------------------------------------------------------------------------------

def record(scenario_name: str, duration_s: float | None, tree: Path) -> list[dict]:
    """The header and one entry a call of ``scenario_name``'s dry run with the qtsd now imported."""
    from qtsd.config import parse_config
    from qtsd.safety.layer import SafetyLayer
    from qtsd.scenario import load_scenario
    from qtsd.sim.dry_run import run_scenario

    config = parse_config({})
    path = tree / "config" / "scenarios" / f"{scenario_name}.toml"
    scenario = load_scenario(path, config)
    if duration_s is not None:
        scenario = scenario.model_copy(update={"duration_s": duration_s})
    layers: list = []  # the configuration each layer was built with, in order
    calls: list[dict] = []
    originals = {name: getattr(SafetyLayer, name) for name in (*CALLED, "__init__")}

    def init(self, config, *args, **kwargs):
        originals["__init__"](self, config, *args, **kwargs)
        self._golden_index, self._golden_depth = len(layers), 0
        layers.append(config.model_dump(mode="json"))

    def wrap(name):
        method = originals[name]

        def recorded(self, *args, **kwargs):
            if self._golden_depth:  # the layer's own calls (decide calls take_events) are not the cycle's
                return method(self, *args, **kwargs)
            given = encode([list(copy.deepcopy(args)), dict(copy.deepcopy(kwargs))])
            self._golden_depth += 1
            try:
                answer = method(self, *args, **kwargs)
            finally:
                self._golden_depth -= 1
            calls.append({"layer": self._golden_index, "call": name, "args": given[0], "kwargs": given[1],
                          "answer": encode(answer), "state": state_after(self)})
            return answer
        return recorded

    SafetyLayer.__init__ = init
    for name in CALLED:
        setattr(SafetyLayer, name, wrap(name))
    try:
        with warnings.catch_warnings():  # a shortened run's summary is not what this records
            warnings.simplefilter("ignore", RuntimeWarning)
            run_scenario(scenario, config, "mpc")
    finally:
        for name, method in originals.items():
            setattr(SafetyLayer, name, method)
    header = {"scenario": scenario_name, "duration_s": scenario.duration_s, "layers": layers}
    return [header, *calls]


def write(path: Path, header: dict, calls: list[dict]) -> None:
    with gzip.GzipFile(path, "wb", mtime=0) as f:  # mtime 0: the same calls make the same bytes
        for entry in (header, *calls):
            f.write((as_line(entry) + "\n").encode())


def read(path: Path) -> tuple[dict, list[dict]]:
    with gzip.open(path, "rt") as f:
        lines = [json.loads(line) for line in f]
    return lines[0], lines[1:]


# -- replay ---------------------------------------------------------------------------------------------------

def replay(header: dict, calls: list[dict]):
    """Each recorded call made again, in order, into a fresh SafetyLayer of today's tree for each recorded one.

    Yields (index, call, what it answered now, the state now): both as canonical JSON lines, to compare
    with ``as_line(call["answer"])`` and ``as_line(call["state"])``.
    """
    from qtsd.config import parse_config
    from qtsd.safety.layer import SafetyLayer

    layers = [SafetyLayer(parse_config(c)) for c in header["layers"]]
    for index, call in enumerate(calls):
        layer = layers[call["layer"]]
        answer = getattr(layer, call["call"])(*decode(call["args"]), **decode(call["kwargs"]))
        yield index, call, as_line(encode(answer)), as_line(state_after(layer))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("tree", type=Path, help="a tree with qtsd/ and config/scenarios/ (e.g. git archive's)")
    parser.add_argument("--commit", required=True, help="the commit the tree is, for the header")
    parser.add_argument("--out", type=Path, default=GOLDEN)
    args = parser.parse_args(argv)
    tree = args.tree.resolve()
    if not (tree / "qtsd" / "safety" / "layer.py").is_file() or not (tree / "config" / "scenarios").is_dir():
        parser.error(f"{tree} has no qtsd/safety/layer.py or config/scenarios/: extract qtsd, drivers and config")
    sys.path.insert(0, str(tree))
    import qtsd
    if Path(qtsd.__file__).resolve().parents[1] != tree:
        parser.error(f"qtsd imported from {qtsd.__file__}, not from {tree}")
    args.out.mkdir(parents=True, exist_ok=True)
    for name, duration_s in SCENARIOS.items():
        header, *calls = record(name, duration_s, tree)
        header = {"commit": args.commit, **header}
        path = args.out / f"{name}.jsonl.gz"
        write(path, header, calls)
        print(f"{path}: {len(calls)} calls, {path.stat().st_size / 1e3:.0f} kB")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
