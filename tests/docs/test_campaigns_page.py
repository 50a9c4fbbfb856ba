"""What docs/campaigns.md shows `qtsd campaign` print for a bad spec is what it prints, through the command
itself, and nothing runs or is written; the spec's defaults are the page's."""

from __future__ import annotations

import re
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


def _page_columns() -> list[str]:
    """The columns the page lists for results.parquet, each abbreviation (`_h4_m` after `segk_offset_h2_m`, "and
    so on" after `segk_cycles_not_auto`) written out, segment k as "segk"."""
    text = re.sub(r"\s+", " ", PAGE)
    listed = text[text.index("one row per run: ") + len("one row per run: "):text.index("and `wall_s`") + 12]
    names: list[str] = []
    for token in re.findall(r"`([\w.]+)`", listed):
        if token.startswith("_"):  # the h4 twin of the h2 column before it
            names.append(names[-1][:names[-1].index("_h2")] + token)
        elif token not in ("ok", "failed", "lost") and token not in names:  # `status`'s values are no columns
            names.append(token)
    from qtsd.campaign.worker import SAFETY_FIELDS

    return names + [f"segk_{f}" for f in SAFETY_FIELDS if f"segk_{f}" not in names]  # "and so on"


def test_the_columns_the_page_lists_are_a_run_s_row(tmp_path):
    """"one row per run: `run_id`, `index`, `seed`, `status` [...], `error`, a column per spec key; per setpoint
    segment k, [...] and `wall_s`": a real run of a two-setpoint campaign, in this process, has those and no other."""
    from qtsd.campaign import runs
    from qtsd.campaign.results import columns
    from qtsd.campaign.spec import load_spec
    from qtsd.campaign.worker import execute_run

    (tmp_path / "short.toml").write_text(
        'duration_s = 240.0\nseed = 1\n[[setpoint]]\nat_s = 0.0\nh2_m = 0.0935\nh4_m = 0.0675\n'
        '[[setpoint]]\nat_s = 120.0\nh2_m = 0.1\nh4_m = 0.07\n')
    (tmp_path / "spec.toml").write_text('scenario = "short.toml"\n[grid]\n"plant.gamma_a" = [0.3]\n')
    spec = load_spec(tmp_path / "spec.toml")
    plan = runs.plan(spec, 0)
    row = execute_run(plan.run_id, plan.scenario_doc, plan.config_doc)
    assert row["status"] == "ok", row["error"]
    expected = _page_columns()
    per_run = [c for c in expected if not c.startswith("segk_")]
    per_segment = [c.replace("segk_", f"seg{k}_") for k in (1, 2) for c in expected if c.startswith("segk_")]
    assert set(row) == set(per_run + per_segment) - {"index", "seed"}  # the client adds those two
    assert set(columns(spec)) == set(per_run + per_segment) | {"plant.gamma_a"}  # and the spec's key


def test_summary_md_holds_what_the_page_says_it_holds(tmp_path, monkeypatch):
    """"`DIR/summary.md`: the runs, the share of runs within 0.1 mm (of all, and of those with every setpoint
    reachable and the model's gain sign), the typical case (median, 90th and 99th percentile of the worst offset,
    and the median run), how many runs the safety layer decided [...], the ten worst runs with their marks
    (`unreachable`, `gain sign`, `safety layer`), and the failed ones" and "With two grid axes or more,
    `DIR/heatmap.png`: the median worst offset over the first two, its cells marked U (a setpoint unreachable) and ±
    (gain sign)"; from a results table written here, whose figures the test works out itself."""
    import matplotlib.pyplot
    import pyarrow as pa
    import pyarrow.parquet as pq

    from qtsd.campaign.spec import load_spec
    from qtsd.campaign.summary import write_summary

    spec_path = tmp_path / "spec.toml"
    spec_path.write_text('samples = 10\n[grid]\n"plant.gamma_a" = [0.2, 0.3]\n"plant.gamma_b" = [0.2, 0.3]\n')
    spec = load_spec(spec_path)
    n = 40
    worst_mm = np.linspace(0.01, 0.4, n)  # 0.01 mm steps: runs 0-9 within 0.1 mm
    unreachable, flipped, trips = np.arange(n) % 4 == 1, np.arange(n) == 35, np.arange(n) == 38
    status = ["ok"] * (n - 1) + ["failed"]
    t = {"run_id": [f"r{i:06d}" for i in range(n)], "status": status,
         "error": [None] * (n - 1) + ["RuntimeError: a test's failure"],
         "plant.gamma_a": [(0.2, 0.3)[i // 20] for i in range(n)], "plant.gamma_b": [(0.2, 0.3)[i // 10 % 2] for i in range(n)],
         "worst_offset_m": list(worst_mm[:-1] * 1e-3) + [None], "failed_solves": [0] * n,
         "unreachable_setpoints": [int(u) for u in unreachable], "gain_sign_differs": [bool(g) for g in flipped],
         "cycles_not_auto": [0] * n, "trips": [int(x) for x in trips], "blind_stops": [0] * n, "gain_alarms": [0] * n}
    out = tmp_path / "out"
    out.mkdir()
    pq.write_table(pa.table(t), out / "results.parquet")
    close = matplotlib.pyplot.close
    monkeypatch.setattr(matplotlib.pyplot, "close", lambda *a: None)  # keep the figures to read them
    try:
        summary = write_summary(spec, out).read_text()
        heatmaps = [matplotlib.pyplot.figure(n) for n in matplotlib.pyplot.get_fignums()
                    if matplotlib.pyplot.figure(n).axes[0].get_title().startswith("median worst offset")]
        texts = [(t.get_position(), t.get_text()) for fig in heatmaps for t in fig.axes[0].texts]
    finally:
        close("all")

    ok = np.array(status) == "ok"
    fair = ok & ~unreachable & ~flipped
    share_all = 100 * np.mean(worst_mm[ok] <= 0.1)
    share_fair = 100 * np.mean(worst_mm[fair] <= 0.1)
    assert f"{n} runs: 4 grid point(s) x 10 sample(s); {n - 1} ok, 1 failed, 0 lost" in summary
    assert f"within 0.1 mm: {share_all:.1f} % of {ok.sum()} runs; {share_fair:.1f} % of {fair.sum()} runs with every " \
           "setpoint reachable and the model's gain sign" in summary
    p50, p90, p99 = np.percentile(worst_mm[ok], [50, 90, 99])
    assert f"worst offset median {p50:.4f} mm, 90th percentile {p90:.4f} mm, 99th {p99:.4f} mm" in summary
    assert "the median run: r000019 (plant.gamma_a = 0.2, plant.gamma_b = 0.3), 0.2000 mm" in summary  # 39 runs: the 20th
    assert "or gain alarms): 1 runs" in summary  # the run with a trip
    worst_rows = [line for line in summary.splitlines() if re.match(r"\| r\d{6} \|", line)]
    assert [r.split("|")[1].strip() for r in worst_rows] == [f"r{i:06d}" for i in range(n - 2, n - 12, -1)]  # ten worst
    marks = {r.split("|")[1].strip(): r.split("|")[-2].strip() for r in worst_rows}
    assert (marks["r000038"], marks["r000037"], marks["r000036"], marks["r000035"]) == (
        "safety layer", "unreachable", "", "gain sign")
    assert "- r000039 (failed): RuntimeError: a test's failure" in summary
    assert (out / "offsets.png").stat().st_size > 0 and (out / "heatmap.png").stat().st_size > 0
    assert len(heatmaps) == 1
    cells = {}
    for (c, r), text in texts:
        value = text.split("\n")
        cells[(("0.2", "0.3")[round(c)], ("0.2", "0.3")[round(r)])] = value
    for (ga, gb), value in cells.items():
        runs = [i for i in range(n - 1) if (t["plant.gamma_a"][i], t["plant.gamma_b"][i]) == (float(ga), float(gb))]
        assert float(value[0]) == pytest.approx(np.median(worst_mm[runs]), rel=1e-2)  # shown to 3 digits
        marks = ("U" if unreachable[runs].any() else "") + ("±" if flipped[runs].any() else "")
        assert (value[1] if len(value) > 1 else "") == marks
    assert len(cells) == 4 and cells[("0.3", "0.3")][1] == "U±" and cells[("0.2", "0.2")][1] == "U"


def test_on_a_non_terminal_the_progress_is_a_line_every_5_s(monkeypatch):
    """"on a non-terminal, a line every 5 s": a run finishing every second for 12 s gives three lines (at the first
    run, 5 s and 10 s later), each a line of its own with no carriage return, and the last run its line."""
    import io
    import types

    from qtsd.campaign import engine

    clock = [100.0]
    monkeypatch.setattr(engine, "time", types.SimpleNamespace(perf_counter=lambda: clock[0]))
    log = io.StringIO()  # not a terminal
    progress = engine.Progress(total=13, reused=0, stream=log)
    for _ in range(12):
        clock[0] += 1.0
        progress.update()
    lines = log.getvalue().splitlines()
    assert [ln.split("  ")[0] for ln in lines] == ["campaign: 1/13 runs", "campaign: 6/13 runs", "campaign: 11/13 runs"]
    assert "\r" not in log.getvalue()
    clock[0] += 1.0
    progress.update(final=True)
    assert log.getvalue().splitlines()[-1].startswith("campaign: 13/13 runs  1.0 runs/s  00:00:00 left")


def test_a_plant_whose_gain_is_singular_is_marked_whichever_split_is_larger():
    """"`gain_sign_differs`: the plant's steady-state gain has the other sign than the model's [...], or it has none
    (γa + γb = 1: the gain is singular)". Johansson, "The quadruple-tank process" (IEEE TCST 8(3), 2000): the
    determinant of the steady-state gain has the sign of 1 - γa - γb here (our γ being the cross-flows), zero at
    γa + γb = 1; the example's grid has that sum in both orders (0.45 + 0.55, 0.55 + 0.45)."""
    from qtsd.campaign.worker import gain_sign

    assert gain_sign(0.45, 0.55) == gain_sign(0.55, 0.45) == 0.0  # in doubles 1 - 0.55 - 0.45 is -5.6e-17
    assert gain_sign(0.25, 0.25) == 1.0 and gain_sign(0.55, 0.55) == -1.0 and gain_sign(0.45, 0.45) == 1.0


@pytest.mark.slow
def test_the_example_s_nearly_singular_cell_is_unmarked_and_its_median_is_the_page_s():
    """"γa = γb = 0.45 (2.8 mm, nearly singular gain, 1 − γa − γb = 0.1) is the one unmarked cell that is not
    offset-free in the 1000 s it has": that cell's 20 runs of config/campaigns/gamma-noise.toml, run here as a
    worker runs them, with neither mark and the page's median worst offset."""
    from qtsd.campaign import runs
    from qtsd.campaign.spec import load_spec
    from qtsd.campaign.worker import execute_run

    said = float(re.search(r"γa = γb = 0\.45 \(([\d.]+) mm, nearly singular", re.sub(r"\s+", " ", PAGE)).group(1))
    spec = load_spec(ROOT / "config" / "campaigns" / "gamma-noise.toml")
    cell = [i for i in range(spec.total_runs)
            if runs.run_params(spec, i)[0]["plant.gamma_a"] == runs.run_params(spec, i)[0]["plant.gamma_b"] == 0.45]
    assert len(cell) == spec.samples == 20
    rows = [execute_run(p.run_id, p.scenario_doc, p.config_doc) for p in (runs.plan(spec, i) for i in cell)]
    assert all(r["status"] == "ok" and not r["unreachable_setpoints"] and not r["gain_sign_differs"] for r in rows)
    median_mm = float(np.median([r["worst_offset_m"] for r in rows])) * 1e3
    assert round(median_mm, 1) == said, median_mm


def test_the_benchmark_s_runs_are_the_page_s():
    """"on 600 s runs of the Table II experiment (150 cycles), per core, [...]" and "a campaign of `--campaign-runs`
    runs (1,000 by default) of the whole Table II experiment (1500 s, 375 cycles) on every core"."""
    import tomllib

    from qtsd.cli.main import build_parser
    from qtsd.config import Config
    from qtsd.scenario import DEFAULT_SCENARIO, parse_scenario
    from qtsd.tools.bench.campaign import SCENARIO, TABLE_II_SCENARIO

    text = re.sub(r"\s+", " ", PAGE)
    period = Config().controller.period_s
    short, whole = parse_scenario(tomllib.loads(SCENARIO)), parse_scenario(tomllib.loads(TABLE_II_SCENARIO))
    assert f"on {short.duration_s:g} s runs of the Table II experiment ({short.duration_s / period:g} cycles)" in text
    default = build_parser().parse_args(["bench"]).campaign_runs
    assert whole == DEFAULT_SCENARIO and default == 1000
    assert (f"`--campaign-runs` runs (1,000 by default) of the whole Table II experiment ({whole.duration_s:g} s, "
            f"{whole.duration_s / period:g} cycles)") in text
