"""qtsd bench prints figures and asserts nothing about them; here only that it runs and says what it measured."""

import re

from qtsd.cli import main


def test_bench_prints_each_figure(capsys):
    assert main(["bench", "--cycles", "60"]) in (0, None)
    out = capsys.readouterr().out
    # 60 steps of the Table II start: the pumps begin on their limit, so PIQP solves some.
    assert re.search(r"controller step .*median +[\d.]+ us +p99 +[\d.]+ us", out)
    assert re.search(r"\d+ steps PIQP_SOLVED:", out)
    steps = [int(n) for n in re.findall(r"(\d+) steps [A-Z_]+:", out)]
    assert sum(steps) == 60  # every step is counted in exactly one path
    assert re.search(r"QP alone, PIQP .*median", out)
    assert re.search(r"dry run with logging .*median [\d,]+x real time", out)
    assert re.search(r"conditions: load average [\d.]+", out)
