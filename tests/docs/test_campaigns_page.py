"""What docs/campaigns.md shows `qtsd campaign` print for a bad spec is what it prints, through the command
itself, and nothing runs or is written; the spec's defaults are the page's."""

from __future__ import annotations

from pathlib import Path

import numpy as np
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


def _results_filling_every_panel(spec, runs: int = 500) -> dict:
    """A results table of ``spec``'s keys whose worst offsets cover the whole log axis (0.01 to 100 mm) at every
    grid value and across the drawn noise, with runs of every mark: wherever a legend stood inside a panel it
    would lie over some of them (in the example it lay over the 0.1 mm line)."""
    rng = np.random.default_rng(3)
    t: dict = {}
    for key, values in spec.grid.items():
        t[key] = [values[i % len(values)] for i in range(runs)]
    for key in spec.random:
        t[key] = list(rng.uniform(0.0, 1.1e-3, runs))
    t["status"] = ["ok"] * runs
    t["worst_offset_m"] = list(10 ** rng.uniform(-5, -1, runs))
    t["unreachable_setpoints"] = [int(i % 5 == 0) for i in range(runs)]
    t["gain_sign_differs"] = [int(i % 7 == 0) for i in range(runs)]
    return t


@pytest.mark.parametrize("spec_text", [
    None,  # the page's example, config/campaigns/gamma-noise.toml: two grid axes and a drawn noise
    '[random]\n"plant.sensor_noise_std_m" = { normal = [5e-4, 2e-4], min = 0.0 }\n',  # one panel, no median line
])
def test_the_offsets_figure_s_legend_hides_no_run_and_names_every_mark(spec_text, tmp_path):
    """"`DIR/offsets.png`: the worst offset against each parameter that varies (the median of each grid value as
    a line) [...] the runs with an unreachable setpoint and those whose gain sign differs are marked apart": a
    reader sees every run, so the legend covers none (tests/helpers/figures.py, in display pixels), names each
    kind of mark, and lies wholly inside the picture."""
    from helpers.figures import hidden_points, legends
    from qtsd.campaign.spec import load_spec
    from qtsd.campaign.summary import offsets_figure
    from qtsd.tools.plot import pyplot

    if spec_text is None:
        path = ROOT / "config" / "campaigns" / "gamma-noise.toml"
    else:
        path = tmp_path / "spec.toml"
        path.write_text(spec_text)
    spec = load_spec(path)
    plt = pyplot()
    fig = offsets_figure(plt, spec, _results_filling_every_panel(spec))
    try:
        assert hidden_points(fig) == []
        (legend,) = legends(fig)
        labels = [text.get_text() for text in legend.get_texts()]
        marks = ["run", "setpoint unreachable", "gain sign differs"]
        assert labels == marks + (["median", "0.1 mm"] if spec.grid else ["0.1 mm"])
        box, canvas = legend.get_window_extent(fig.canvas.get_renderer()), fig.bbox
        assert canvas.x0 <= box.x0 and box.x1 <= canvas.x1 and canvas.y0 <= box.y0 and box.y1 <= canvas.y1
    finally:
        plt.close(fig)
