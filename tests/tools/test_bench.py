"""qtsd bench prints figures and asserts nothing about them; here only that it runs and says what it measured."""

import pytest
import re

from qtsd.cli.main import main


@pytest.mark.slow
def test_bench_prints_each_figure(capsys):
    assert main(["bench", "--cycles", "60"]) in (0, None)
    out = capsys.readouterr().out
    # 60 steps of the Table II start: the pumps begin on their limit, so the constrained path solves some
    # (a certified active set, or PIQP).
    assert re.search(r"controller step .*median +[\d.]+ us +p99 +[\d.]+ us", out)
    assert re.search(r"least of 5 runs: +median +[\d.]+ us +p99 +[\d.]+ us", out)
    assert re.search(r"\d+ steps (ACTIVE_SET|PIQP_SOLVED):", out)
    steps = [int(n) for n in re.findall(r"(\d+) steps [A-Z_]+:", out)]
    assert sum(steps) == 60  # every step is counted in exactly one path
    assert re.search(r"PIQP per step: [\d.]+ solves .*[\d.]+ iterations", out)
    assert re.search(r"QP alone, PIQP .*median", out)
    assert re.search(r"dry run with logging .*median [\d,]+x real time", out)
    assert re.search(r"simulated plant a 4 s period .*: +median +[\d.]+ us +p99 +[\d.]+ us", out)
    assert re.search(r"eq. \(1\)'s integration alone.*: +median +[\d.]+ us", out)
    assert re.search(r"a short run's fixed cost .*: median [\d.]+ ms +p99 [\d.]+ ms", out)
    assert re.search(r"dry run with logging, 6 h scenario .*: median [\d,]+x real time", out)
    assert re.search(r"conditions: load average [\d.]+", out)


@pytest.mark.slow
def test_bench_against_a_revision_prints_both_trees_figures_and_their_ratios(capsys):
    # HEAD is in every clone; the issue-11 baseline (920870a) is what the note's figures compare with.
    assert main(["bench", "--against", "HEAD", "--rounds", "1", "--cycles", "30"]) in (0, None)
    out = capsys.readouterr().out
    for figure in ("step median [us]", "step p99 [us]", "dry run [x real time]", "logging cost [us/cycle]",
                   "daemon memory, serving [MB]", "daemon memory, cycle 200 [MB]", "log a day, compacted [MB]"):
        row = re.search(re.escape(figure) + r" +(-?[\d.]+) +(-?[\d.]+) +(-?[\d.]+)$", out, re.M)
        assert row, figure
        old, new, ratio = map(float, row.groups())
        assert abs(ratio - new / old) < 0.01 + 0.01 * abs(ratio)  # the ratio is of the figures printed
        if "logging" not in figure:  # a cost is a difference of two timings and may come out below zero
            assert old > 0 and new > 0


@pytest.mark.slow
def test_bench_against_an_unknown_revision_says_so_in_one_line(capsys):
    assert main(["bench", "--against", "no-such-revision-x"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no-such-revision-x" in err[0]


def _us(label: str, out: str) -> tuple[float, float]:
    """(median, p99) in microseconds of the line that starts with ``label``."""
    found = re.search(rf"{re.escape(label)}.*median +([\d.]+) us +p99 +([\d.]+) us", out)
    assert found, (label, out)
    return float(found[1]), float(found[2])


@pytest.mark.slow
def test_bench_relinearise_prints_the_cycle_times_and_both_iaes(capsys):
    assert main(["bench", "--relinearise", "--cycles", "160"]) in (0, None)
    out = capsys.readouterr().out
    assert re.search(r"\d+ re-linearisations", out) and not re.search(r" 0 re-linearisations", out)
    _us("re-linearising cycle (target moved; first on the new model)", out)
    _us("the same cycles, linearisation fixed", out)
    _us("other cycle, linearisation target", out)
    _us("rebuild at a new operating point", out)
    _us("return to the configured point, kept design", out)  # the fourth setpoint (cycle 150) is that point
    _us("the threshold check alone", out)
    assert re.search(r"dual active-set method \(the guesses went round\): \d+ steps need it, \d+ of its steps", out)
    target, fixed = _us("every cycle, linearisation target", out), _us("every cycle, linearisation fixed", out)
    ratio = re.search(r"target / fixed, every cycle: median ([\d.]+), p99 ([\d.]+)", out)
    assert ratio, out  # the ratios of the figures printed (rounded to 0.1 us and 0.01)
    assert abs(float(ratio[1]) - target[0] / fixed[0]) < 0.01
    assert abs(float(ratio[2]) - target[1] / fixed[1]) < 0.01
    for lin in ("fixed", "target"):
        assert re.search(rf"linearisation {lin} *: IAE h2 +[\d.]+, h4 +[\d.]+, sum +[\d.]+ mm\*s", out)


@pytest.mark.slow
def test_bench_campaign_prints_the_per_core_ratio_the_scaling_and_the_large_campaign(capsys):
    assert main(["bench", "--campaign", "--campaign-runs-per-core", "4", "--campaign-runs", "4"]) in (0, None)
    out = capsys.readouterr().out
    rounds = re.findall(r"round \d: bare loop ([\d.]+) then ([\d.]+) runs/s \((\d+), (\d+) ms CPU a run\); "
                        r"campaign on 1 worker ([\d.]+) runs/s \((\d+) ms CPU a run\)", out)
    assert len(rounds) == 2, out
    ratios = re.search(r"per core, campaign / bare loop: ([\d.]+) % by wall time, ([\d.]+) % by CPU time", out)
    two = re.search(r"campaign on 2 workers ([\d.]+) runs/s -> ([\d.]+)x one worker .*inside a run ([\d.]+) %", out)
    assert ratios and two, out
    best = max(float(r[4]) for r in rounds)
    assert abs(float(two[2]) - float(two[1]) / best) < 0.01 + 0.01 * float(two[2])  # the ratio of the figures printed
    walls = sorted(float(r[4]) / ((float(r[0]) + float(r[1])) / 2) for r in rounds)
    assert abs(float(ratios[1]) - 100 * sum(walls) / 2) < 0.2 + 0.01 * float(ratios[1])  # median of two: their mean
    assert 0 < float(two[3]) <= 100.5  # a share of the workers' time
    big = re.search(r"campaign of 4 Table II runs \(1500 s, 375 cycles\), (\d+) workers: [\d.]+ runs/s "
                    r".*inside a run [\d.]+ %", out)
    cpu = re.search(r"its CPU a run: the workers ([\d.]+) ms, this process .*?\) ([\d.]+) ms; with a core to each "
                    r"worker, 4 runs would take ([\d.]+) s", out)
    assert big and cpu, out
    # a Table II run is 375 cycles of the dry run: tens of milliseconds of a worker's CPU at the least
    assert float(cpu[1]) > 10 and abs(float(cpu[3]) - 4 * float(cpu[1]) / 1e3 / int(big[1])) < 0.06


def test_the_campaign_benchmarks_large_campaign_runs_the_papers_table_ii_experiment():
    import tomllib

    from qtsd.scenario import DEFAULT_SCENARIO, parse_scenario
    from qtsd.tools.bench.campaign import TABLE_II_SCENARIO

    assert parse_scenario(tomllib.loads(TABLE_II_SCENARIO)) == DEFAULT_SCENARIO


@pytest.mark.slow
def test_bench_cli_prints_each_commands_wall_time_and_memory(capsys):
    assert main(["bench", "--cli", "--cli-runs", "3"]) in (0, None)
    out = capsys.readouterr().out
    for command in ("qtsd --help", "qtsd ctl --help", "qtsd ctl status"):
        row = re.search(re.escape(command) + r" +median +([\d.]+) ms +p99 +([\d.]+) ms +max +([\d.]+) ms +"
                        r"memory +([\d.]+) MB +\(3 runs\)$", out, re.M)
        assert row, command
        median, p99, top, memory = map(float, row.groups())
        assert 0 < median <= p99 <= top and memory > 0
    assert re.search(r"conditions at start: load average [\d.]+", out)
    assert re.search(r"conditions at end: load average [\d.]+", out)


@pytest.mark.slow
def test_bench_safety_prints_the_layer_s_cycle_its_calls_and_that_the_replay_answered_as_the_dry_run(capsys):
    assert main(["bench", "--safety", "--safety-cycles", "40"]) in (0, None)
    out = capsys.readouterr().out
    assert re.search(r"safety layer a cycle \(40 cycles\): median +[\d.]+ us +p99 +[\d.]+ us", out)
    calls = float(re.search(r"Python calls a cycle \(cProfile\): ([\d.]+)", out)[1])
    assert 10 < calls < 1000  # a count of the layer's calls, not of the replay's loop
    # the replay gives the layer what the dry run gave it, so it answers the same (a replay that did not
    # would time something else)
    assert "every replay answered as the dry run's layer did: yes" in out


@pytest.mark.slow
def test_bench_recorder_prints_a_message_s_cost_its_calls_and_the_log_a_day_once_compacted(capsys):
    # 100 cycles, not 300: this asserts the printout's shape and that the compaction was waited for, no figure
    # (compacted 318 B a cycle against 1026 B open at 100 cycles, 214 against 920 at 300); the per-field
    # table's zstd calls cost most of the run, and fewer cycles make each of them cheaper
    assert main(["bench", "--recorder", "--cycles", "100"]) in (0, None)
    out = capsys.readouterr().out
    assert re.search(r"a message \(write\) median +[\d.]+ us +p99 +[\d.]+ us", out)
    assert re.search(r"calls per recorded daemon cycle \(write \+ commit\): [\d.]+", out)
    assert re.search(r"a message's parts \(medians\): encoding [\d.]+ us, JSON [\d.]+ us, MCAP record [\d.]+ us", out)
    per_cycle = re.search(r"log size: (\d+) B per cycle in the file being written .*, (\d+) B once closed and compacted",
                          out)
    assert per_cycle and int(per_cycle[2]) < int(per_cycle[1])  # the compaction was waited for, not skipped
    assert re.search(r"-> [\d.]+ MB per day of operation at 4 s", out)
