"""The word of docs/getting-started.md ("The tests") on the two lanes: an unmarked test that starts a process or sleeps fails, saying so."""

import pytest

pytest_plugins = ["pytester"]

CASES = '''
import subprocess, time
import pytest

def test_starts_a_process():
    subprocess.run(["true"], check=True)

def test_sleeps_on_the_wall_clock():
    for _ in range(3):
        time.sleep(0.4)

def test_a_short_sleep_is_fine():
    time.sleep(0.05)

@pytest.mark.slow
def test_marked_may_start_one():
    subprocess.run(["true"], check=True)
'''


def _inner_session(pytester, **test_files):
    """A pytest session of its own over these test files, with the lanes guard (helpers.lanes) on."""
    pytester.makeconftest('pytest_plugins = ["helpers.lanes"]')
    pytester.makeini('[pytest]\nmarkers = slow: slow\n')
    pytester.makepyfile(**test_files)
    return pytester.runpytest_inprocess("-q", "-p", "no:cacheprovider")


@pytest.mark.slow  # its inner tests start a process inside this one
def test_an_unmarked_test_that_starts_a_process_or_sleeps_fails_and_says_to_mark_it(pytester):
    result = _inner_session(pytester, test_cases=CASES)
    result.assert_outcomes(passed=2, failed=2)
    result.stdout.fnmatch_lines(["*test_starts_a_process starts a process: mark it @pytest.mark.slow*",
                                 "*test_sleeps_on_the_wall_clock sleeps 1.2 s on the wall clock: mark it*"])
    fast = pytester.runpytest_inprocess("-q", "-p", "no:cacheprovider", "-m", "not slow")
    fast.assert_outcomes(passed=1, failed=2, deselected=1)


WARM_CASES = '''
import subprocess
import pytest
from helpers import warm

HELP = warm.COMMAND + ["check", "--help"]

@pytest.mark.slow
def test_marked_starts_the_warm_interpreter():
    with warm.popen(HELP, stdout=subprocess.DEVNULL, env=warm.default_env()) as forked:
        assert isinstance(forked, warm.Forked)
    assert forked.returncode == 0

def test_forks_from_the_running_warm_interpreter():
    warm.run(HELP, capture_output=True, env=warm.default_env())
'''


@pytest.mark.slow  # its inner tests start the warm interpreter (tests/helpers/warm.py)
def test_a_command_forked_from_the_warm_interpreter_is_a_process_the_guard_sees(pytester):
    """Once the warm interpreter runs, a command forked from it needs no Popen in the test: still flagged."""
    result = _inner_session(pytester, test_warm_cases=WARM_CASES)
    result.assert_outcomes(passed=1, failed=1)
    result.stdout.fnmatch_lines(["*test_forks_from_the_running_warm_interpreter starts a process: mark it*"])
