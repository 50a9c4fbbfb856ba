"""What docs/commands.md states of the defaults of the commands that no other test held."""

from __future__ import annotations

import re
from pathlib import Path

from qtsd.cli.main import main

ROOT = Path(__file__).resolve().parents[2]
PAGE = re.sub(r"\s+", " ", (ROOT / "docs" / "commands.md").read_text())


def test_without_a_scenario_qtsd_sim_runs_the_shipped_table2_file(capsys):
    """"Without SCENARIO, `qtsd sim` runs `config/scenarios/paper-table2.toml`." - the same summary, figure for
    figure, but for the wall time it took."""
    assert "Without SCENARIO, `qtsd sim` runs `config/scenarios/paper-table2.toml`." in PAGE
    assert main(["sim"]) == 0
    default = capsys.readouterr().out.splitlines()
    assert main(["sim", str(ROOT / "config" / "scenarios" / "paper-table2.toml")]) == 0
    shipped = capsys.readouterr().out.splitlines()
    assert len(default) > 8 and default[1:] == shipped[1:]
    assert default[0].split(" simulated in ")[0] == shipped[0].split(" simulated in ")[0]


def test_without_a_config_qtsd_uses_what_config_sim_toml_spells_out(capsys):
    """"Without CONFIG, qtsd uses the built-in defaults: the paper's rig and tuning, which `config/sim.toml`
    spells out." """
    from qtsd.config import Config, load_config

    assert "Without CONFIG, qtsd uses the built-in defaults: the paper's rig and tuning, which `config/sim.toml` " \
           "spells out." in PAGE
    assert load_config(ROOT / "config" / "sim.toml") == Config()


def test_the_bench_defaults_the_table_gives_are_the_parser_s():
    """"a campaign of M runs (default 1,000)", "over 10,000 cycles at a 20 ms period", "(median, p99, worst of N
    fresh processes, default 20)" """
    from qtsd.cli.main import build_parser

    args = build_parser().parse_args(["bench"])
    assert f"a campaign of M runs (default {args.campaign_runs:,})" in PAGE
    assert f"over {args.loop_cycles:,} cycles at a 20 ms period" in PAGE
    assert f"worst of N fresh processes, default {args.cli_runs})" in PAGE
