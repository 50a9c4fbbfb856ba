"""Fuzz: mutated scenarios through `qtsd sim`, as a user runs it.

Every case either runs to the end (status 0, nothing on stderr) or is refused
with status 2 and exactly one "qtsd sim:" line; never a traceback (docs/commands.md,
"Commands"). Fixed seed; the cases are mutations of the shipped
config/scenarios/*.toml (tests/helpers/fuzz_toml.py). The dry runs use a 60 s period
(a 1 h one for scenarios longer than 1.4 days) so that a case takes
milliseconds: the scenario is what is fuzzed, not the controller.
"""

from __future__ import annotations

import pytest
import random
import sys
import tomllib
import warnings

from helpers import warm
from helpers.fuzz_toml import ROOT, cases, judge, run_cli

pytestmark = pytest.mark.slow  # starts processes or waits on the wall clock (tests/helpers/lanes.py)

SCENARIOS = sorted((ROOT / "config" / "scenarios").glob("*.toml"))
SEED = 20261217
N_CASES = 300


def _duration(data: bytes) -> float:
    try:
        d = tomllib.loads(data.decode()).get("duration_s")
    except (UnicodeDecodeError, tomllib.TOMLDecodeError, RecursionError):
        return 0.0
    return float(d) if isinstance(d, (int, float)) and not isinstance(d, bool) else 0.0


def test_mutated_scenarios_run_or_are_refused_in_one_line(tmp_path):
    configs = {}
    for period in (60, 3600):
        configs[period] = tmp_path / f"period-{period}.toml"
        configs[period].write_text(f"[controller]\nperiod_s = {period}\n")
    path = tmp_path / "fuzz.toml"
    problems, statuses = [], []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        for what, data in cases(random.Random(SEED), SCENARIOS, N_CASES):
            path.write_bytes(data)
            config = configs[3600 if _duration(data) > 120_000 else 60]
            status, out, err, escaped = run_cli(["sim", str(path), "--config", str(config)])
            statuses.append(status)
            problem = judge(what, status, out, err, escaped, "sim")
            if problem is None and status == 0 and "cycles" not in out:
                problem = f"{what}: status 0 without the run's summary"
            if problem:
                problems.append(problem + "\n--- case:\n" + data[:800].decode(errors="replace"))
    assert not problems, f"{len(problems)} of {N_CASES} cases broke the promise; the first:\n" + "\n\n".join(
        problems[:3])
    assert statuses.count(2) > N_CASES // 3 and statuses.count(0) > 10


def test_a_few_cases_through_a_real_process(tmp_path):
    config = tmp_path / "period-60.toml"
    config.write_text("[controller]\nperiod_s = 60\n")
    for what, data in cases(random.Random(SEED + 1), SCENARIOS, 2):
        path = tmp_path / "fuzz.toml"
        path.write_bytes(data)
        if _duration(data) > 120_000:
            continue
        r = warm.run([sys.executable, "-m", "qtsd.cli", "sim", str(path), "--config", str(config)],
                           capture_output=True, text=True, timeout=120)
        assert judge(what, r.returncode, r.stdout, r.stderr, None, "sim") is None, r.stderr
