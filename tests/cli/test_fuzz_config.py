"""Fuzz: mutated configurations through `qtsd check`, as a user runs it.

Every case either runs `qtsd check` cleanly (status 0, nothing on stderr) or
is refused with status 2 and exactly one "qtsd check:" line; never a traceback
(docs/commands.md, "Commands": an error in a file prints one message and exits with 2).
Fixed seed, so a failure is the same case on every run; the cases are
mutations of the shipped config/*.toml (tests/helpers/fuzz_toml.py says which).
"""

from __future__ import annotations

import random
import sys
import warnings

import pytest
from helpers import warm
from helpers.fuzz_toml import ROOT, cases, judge, run_cli

pytestmark = pytest.mark.slow  # starts processes or waits on the wall clock (tests/helpers/lanes.py)

CONFIGS = sorted((ROOT / "config").glob("*.toml"))
SEED = 20261216
N_CASES = 300


def _check(tmp_path, what, data):
    path = tmp_path / "fuzz.toml"
    path.write_bytes(data)
    status, out, err, escaped = run_cli(["check", str(path)])
    problem = judge(what, status, out, err, escaped, "check")
    if problem is None and status == 0 and "configuration valid" not in out:
        problem = f"{what}: status 0 without the check's report"
    return status, problem


def test_mutated_configurations_are_checked_or_refused_in_one_line(tmp_path):
    problems, statuses = [], []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # numpy on extreme values; not what is judged here
        for what, data in cases(random.Random(SEED), CONFIGS, N_CASES):
            status, problem = _check(tmp_path, what, data)
            statuses.append(status)
            if problem:
                problems.append(problem + "\n--- case:\n" + data[:800].decode(errors="replace"))
    assert not problems, f"{len(problems)} of {N_CASES} cases broke the promise; the first:\n" + "\n\n".join(
        problems[:3])
    # The fuzz exercises both outcomes: most mutations are refused, some are still valid files.
    assert statuses.count(2) > N_CASES // 2 and statuses.count(0) > 10


@pytest.mark.parametrize("k", [0, 1])
def test_a_few_cases_through_a_real_process(tmp_path, k):
    # The same promise when qtsd starts as a process: no warning or traceback reaches stderr.
    rng = random.Random(SEED + 1)
    what, data = list(cases(rng, CONFIGS, 2))[k]
    path = tmp_path / "fuzz.toml"
    path.write_bytes(data)
    r = warm.run([sys.executable, "-m", "qtsd.cli", "check", str(path)], capture_output=True, text=True,
                       timeout=120)
    assert judge(what, r.returncode, r.stdout, r.stderr, None, "check") is None, r.stderr
