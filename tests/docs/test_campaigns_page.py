"""What docs/campaigns.md shows `qtsd campaign` print for a bad spec is what it prints, through the command
itself, and nothing runs or is written; the spec's defaults are the page's."""

from __future__ import annotations

from pathlib import Path

import pytest

from qtsd.cli.main import main

ROOT = Path(__file__).resolve().parents[2]
PAGE = (ROOT / "docs" / "campaigns.md").read_text()


def _shown_refusals() -> list[str]:
    """The indented `qtsd campaign: spec.toml: ...` lines of the page."""
    return [ln.strip() for ln in PAGE.splitlines() if ln.startswith("    qtsd campaign: spec.toml: ")]


@pytest.mark.parametrize("spec, starts", [
    ('[grid]\n"plant.gamma_a" = [0.3, 1.5]\n', 'qtsd campaign: spec.toml: [grid] "plant.gamma_a"'),
    ('[grid]\n"driver.kind" = ["sim"]\n', 'qtsd campaign: spec.toml: "driver.kind"'),
])
def test_the_refusals_the_page_shows_are_what_the_command_prints(spec, starts, tmp_path, capsys, monkeypatch):
    """"A key that no dry run reads is refused by name, with the reason, before anything runs" and "Each grid value
    [...] is checked alone first, so that the message names the key", as the page prints them."""
    (shown,) = [ln for ln in _shown_refusals() if ln.startswith(starts)]
    (tmp_path / "spec.toml").write_text(spec)
    monkeypatch.chdir(tmp_path)
    assert main(["campaign", "spec.toml", "--out", "out"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == shown
    assert not (tmp_path / "out").exists()  # nothing ran, nothing was written


def test_the_spec_s_defaults_are_the_page_s(tmp_path):
    """"samples = 20 # runs per grid point (default 1)", "seed = 1 # the campaign's seed (default 0)", the base
    scenario "(default: the built-in Table II)" and configuration "(default: the built-in one)"."""
    from qtsd.campaign.spec import load_spec
    from qtsd.config import Config
    from qtsd.scenario import DEFAULT_SCENARIO, parse_scenario

    for said in ("# runs per grid point (default 1)", "# the campaign's seed (default 0)",
                 "# the base scenario (default: the built-in Table II)",
                 "# the base configuration (default: the built-in one)"):
        assert said in PAGE
    path = tmp_path / "spec.toml"
    path.write_text('[grid]\n"plant.gamma_a" = [0.3]\n')
    spec = load_spec(path)
    assert spec.samples == 1 and spec.seed == 0 and spec.total_runs == 1
    assert spec.scenario_path is None and spec.config_path is None
    assert parse_scenario(spec.scenario_doc) == DEFAULT_SCENARIO
    assert Config.model_validate(spec.config_doc) == Config()
