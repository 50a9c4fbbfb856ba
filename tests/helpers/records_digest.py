"""Every result of 22 dry runs, timings aside: the check a change that must keep every result is held to.

`python tests/helpers/records_digest.py OUT.json` (from the checkout, with its interpreter) writes every
message of 22 logged dry runs (every shipped scenario, and Table II, the sensor faults and the fault drill
with the LQR, successive linearisation, the input and output disturbance models, adaptation advise and
adopt) and every in-memory record and plant truth of the same runs unlogged, floats by their bits;
`... OUT.json --against REF.json` also compares with a reference written the same way from another tree:
"identical", or the first difference of each run that differs and exit status 1. About 80 s on the
project's 2-core sandbox. Issue 21's speed work (2026-12-21/22) was held to it, commit by commit.
"""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
# measured wall times and what is computed from them: they differ from run to run by nature
TIMING = frozenset({"qp_solve_s", "compute_s", "start_error_s", "cycle_s", "between_cycles_s", "read_s", "write_s",
                    "wall_s", "speed", "started_wall_s"})


def cases(root: Path = ROOT):
    """(name, configuration changes, scenario file, controller kind) of each run."""
    scenarios = root / "config" / "scenarios"
    for s in sorted(scenarios.glob("*.toml")):
        yield s.stem, {}, s, "mpc"
    table2, faults, drill = scenarios / "paper-table2.toml", scenarios / "sensor-faults.toml", scenarios / "fault-drill.toml"
    mismatch = scenarios / "gamma-mismatch.toml"
    target = {"model": {"linearisation": "target"}}
    yield "table2-lqr", {}, table2, "lqr"
    yield "table2-target", target, table2, "mpc"
    yield "faults-target", target, faults, "mpc"
    yield "table2-input", {"observer": {"disturbance_model": "input"}}, table2, "mpc"
    yield "table2-output", {"observer": {"disturbance_model": "output"}}, table2, "mpc"
    yield "mismatch-advise", {"model": {"adaptation": "advise"}}, mismatch, "mpc"
    yield "mismatch-adopt", {"model": {"adaptation": "adopt"}}, mismatch, "mpc"
    yield "drill-lqr", {}, drill, "lqr"
    yield "drill-target", target, drill, "mpc"


def without_timings(obj):
    if isinstance(obj, dict):
        return {k: without_timings(v) for k, v in obj.items() if k not in TIMING}
    if isinstance(obj, list):
        return [without_timings(v) for v in obj]
    return obj


def _plain(value):
    import numpy as np

    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, (np.floating, np.integer, np.bool_)):
        return value.item()
    return repr(value)


def _logged(path: Path) -> list:
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        return [[channel.topic, without_timings(json.loads(message.data))]
                for _, channel, message in make_reader(f).iter_messages(log_time_order=True)]


def digest(root: Path = ROOT, only: set[str] | None = None) -> dict:
    """{run: its logged messages, "run (in memory)": its records and truths} for each case (or those in ``only``)."""
    from qtsd.config import parse_config
    from qtsd.scenario import load_scenario
    from qtsd.sim.dry_run import run_scenario

    out: dict = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, changes, scenario_path, kind in cases(root):
            if only is not None and name not in only:
                continue
            config = parse_config(changes)
            scenario = load_scenario(scenario_path, config)
            log = Path(tmp) / f"{name}.mcap"
            run_scenario(scenario, config, kind, log)
            out[name] = _logged(log)
            seen: list = []

            def observe(runner, t_s, record, truth, seen=seen):
                seen.append(json.loads(json.dumps([without_timings(record), without_timings(truth)], default=_plain)))
            run_scenario(scenario, config, kind, observers=(observe,))  # unlogged, in memory: exact to the bit
            out[name + " (in memory)"] = seen
    return out


def differences(reference: dict, new: dict) -> list[str]:
    """One line for each run of ``reference`` that ``new`` does not give identically: where it first differs."""
    lines = []
    for name, ref in reference.items():
        got = new.get(name)
        if got == ref:
            continue
        if got is None or len(got) != len(ref):
            lines.append(f"{name}: {len(ref)} messages in the reference, {None if got is None else len(got)} here")
            continue
        i, (a, b) = next((i, pair) for i, pair in enumerate(zip(ref, got)) if pair[0] != pair[1])
        if isinstance(a[1], dict) and isinstance(b[1], dict):
            keys = sorted(k for k in set(a[1]) | set(b[1]) if a[1].get(k) != b[1].get(k))
            lines.append(f"{name}: message {i} ({a[0]}) differs in {keys[:8]}: "
                         f"{[(k, a[1].get(k), b[1].get(k)) for k in keys[:3]]}")
        else:
            lines.append(f"{name}: message {i} differs: {a!r} against {b!r}"[:400])
    return lines


def main(argv: list[str]) -> int:
    if len(argv) not in (1, 3) or (len(argv) == 3 and argv[1] != "--against"):
        print("usage: records_digest.py OUT.json [--against REF.json]", file=sys.stderr)
        return 2
    new = digest()
    Path(argv[0]).write_text(json.dumps(new))
    if len(argv) == 1:
        return 0
    lines = differences(json.loads(Path(argv[2]).read_text()), new)
    print("\n".join(lines) if lines else "identical")
    return 1 if lines else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
