"""docs/performance.md: every figure says when and at what load it was measured, and what the page says of the
benchmarks and the code behind the figures (the commands, their set-ups, the bounds the figures are read
against) is what the command line and the code have. The figures themselves are the machine's and are not
held by a test (a timed test proves nothing on a shared machine); the behaviours are."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
TEXT = (ROOT / "docs" / "performance.md").read_text()
PAGE = re.sub(r"\s+", " ", TEXT)

# a measured figure: a number with a unit of time, memory, speed or CPU share
FIGURE = re.compile(r"\d[\d,.]*\s?(µs|ms|MB|x real time|runs/s|% of one core| s\b)")
DATE = re.compile(r"20\d\d-\d\d-\d\d")
# what is a bound checked by a test, not a measurement of the machine: the integrator's error (its test)
BOUND = "tests/plant/test_integration_error.py"


def _blocks() -> list[tuple[str, str]]:
    """(section, block) for each paragraph, list item or table of the page; a table belongs to the text that
    introduces it."""
    out: list[tuple[str, str]] = []
    section = ""
    for chunk in re.split(r"\n\s*\n", TEXT):
        text = chunk.strip()
        if text.startswith("#"):
            section = text.splitlines()[0].lstrip("# ")
            text = "\n".join(text.splitlines()[1:]).strip()
            if not text:
                continue
        for item in re.split(r"\n(?=- )", text):
            if item.lstrip().startswith("|") and out and out[-1][0] == section:
                out[-1] = (section, out[-1][1] + "\n" + item)
            else:
                out.append((section, item))
    return out


def test_every_figure_says_its_date_and_load_or_continues_a_measurement_that_does():
    """A block with a measured figure names its date and its load average, or follows one in its section that
    does (the sentence after a table, which reads it)."""
    undated = []
    dated_in = set()
    for section, block in _blocks():
        if DATE.search(block) and "load" in block:
            dated_in.add(section)
        elif FIGURE.search(block) and BOUND not in block and section not in dated_in:
            undated.append(f"{section}: {block[:100]}")
    assert undated == []


def test_every_bench_flag_the_page_names_is_one_of_qtsd_bench():
    from qtsd.cli.main import build_parser

    bench = build_parser()._subparsers._group_actions[0].choices["bench"]
    flags = {f for a in bench._actions for f in a.option_strings}
    named = set(re.findall(r"`qtsd bench((?: --[a-z-]+(?: [A-Z0-9a-z]+)?)*)`", PAGE))
    used = {f for n in named for f in re.findall(r"--[a-z-]+", n)}
    assert used and used <= flags, used - flags


def test_the_bench_set_ups_the_page_gives_are_the_commands():
    """"`qtsd bench` (2000 steps of the Table II scenario, horizon 30, 8 free moves)"; "`qtsd bench --cli`, 20
    fresh processes each"; "150 cycles at a 200 ms wall period"; the --safety replay's "first 3,600 cycles (4 h)
    of `config/scenarios/weekend.toml`", "replays them five times"."""
    from qtsd.cli.main import build_parser
    from qtsd.config import Config
    from qtsd.tools.bench import safety

    args = build_parser().parse_args(["bench"])
    c = Config().controller
    assert f"`qtsd bench` ({args.cycles} steps of the Table II scenario, horizon {c.horizon}, " \
           f"{c.control_horizon} free moves)" in PAGE
    assert f"(`qtsd bench --cli`, {args.cli_runs} fresh processes each" in PAGE
    live = (ROOT / "qtsd" / "tools" / "bench" / "live.py").read_text()
    speed = float(re.search(r'\["run", "--speed", "([\d.]+)"', live).group(1))
    said = re.search(r"\(\d+ of (\d+) cycles at a (\d+) ms wall period\)", PAGE)
    assert said and (int(said.group(1)), float(said.group(2))) == (args.live_cycles, 4.0 / speed * 1e3)
    assert safety.WEEKEND.name == "weekend.toml" and safety.WEEKEND_CYCLES == args.safety_cycles == 3600
    assert f"It runs the first 3,600 cycles ({3600 * 4 / 3600:g} h) of `config/scenarios/weekend.toml`" in PAGE
    assert safety.REPLAYS == 5 and "replays them five times into a fresh layer" in PAGE


def test_the_loop_s_limits_are_the_daemon_s_and_the_unit_s():
    """"`--speed` refuses a wall period below 10 ms (qtsd.service.daemon.MIN_PERIOD_WALL_S)"; "The unit allows
    10 s (`TimeoutStopSec`)"; the loop's real-time row is the unit's scheduling."""
    from qtsd.service.daemon import MIN_PERIOD_WALL_S

    assert f"`--speed` refuses a wall period below {MIN_PERIOD_WALL_S * 1e3:g} ms" in PAGE
    assert f"| {MIN_PERIOD_WALL_S * 1e3:g} ms wall period, the shortest `--speed` accepts" in PAGE
    unit = (ROOT / "systemd" / "qtsd.service").read_text()
    stop_s = re.search(r"^TimeoutStopSec=(\d+)s$", unit, re.M).group(1)
    assert f"The unit allows {stop_s} s (`TimeoutStopSec`)" in PAGE
    # "one busy process, `SCHED_FIFO` 20 (as the unit file runs it)"
    policy = re.search(r"^CPUSchedulingPolicy=(\w+)$", unit, re.M).group(1)
    priority = re.search(r"^CPUSchedulingPriority=(\d+)$", unit, re.M).group(1)
    assert f"`SCHED_{policy.upper()}` {priority} (as the unit file runs it)" in PAGE


def test_the_commits_and_windows_the_page_names_are_the_code_s():
    """"a commit every 75 cycles" (a dry run's); the gain check's window "300 s of plant time, every 75th cycle
    at 4 s"; the campaign's "a task holds up to 8 runs" and "one BLAS thread" a worker."""
    from qtsd.campaign.engine import ONE_BLAS_THREAD, RUNS_PER_TASK
    from qtsd.runtime.runner import DRY_RUN_COMMIT_CYCLES
    from qtsd.safety.gain import WINDOW_S

    assert f"a commit every {DRY_RUN_COMMIT_CYCLES} cycles" in PAGE
    assert f"once a window ({WINDOW_S:g} s of plant time, every {round(WINDOW_S / 4.0)}th cycle at 4 s" in PAGE
    assert f"a task holds up to {RUNS_PER_TASK} runs" in PAGE
    assert ONE_BLAS_THREAD["OPENBLAS_NUM_THREADS"] == "1" and "has one BLAS thread (qtsd.campaign.engine" in PAGE


def test_the_tests_the_page_cites_exist():
    cited = set(re.findall(r"tests/[\w/]+\.py", PAGE))
    assert cited and [t for t in cited if not (ROOT / t).exists()] == []
