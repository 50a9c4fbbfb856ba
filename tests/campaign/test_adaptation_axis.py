"""A campaign that varies ``model.adaptation``: a string-valued key, in [grid] and as a [random] choice.

The spec takes any TOML value for a key and the configuration's own validation judges it
(qtsd.campaign.spec: "whether its value is valid is the loaders' word"), so a string axis needs
nothing of its own; these tests hold that, on a real Dask cluster (the embedded LocalCluster of
2 workers, through the command line) for the grid. The plant is the Table II mismatch (gammas
0.40/0.35 against the model's 0.25/0.25, 0.5 mm noise) for 600 s: the estimator's first window
fills at 300 s (docs/adaptation.md), so the adopting run adopts once its window is full.
"""

from __future__ import annotations

import pytest

from conftest import table, write_spec
from helpers.fuzz_toml import run_cli

from qtsd.campaign.runs import check_all, run_params
from qtsd.campaign.spec import load_spec
from qtsd.errors import ConfigError

SCENARIO = """\
duration_s = 600.0
seed = 1
[plant]
gamma_a = 0.40
gamma_b = 0.35
initial_levels_m = [0.06, 0.05, 0.05, 0.04]
sensor_noise_std_m = 0.0005
[[setpoint]]
at_s = 0.0
h2_m = 0.0935
h4_m = 0.0675
"""
GRID = """\
scenario = "short.toml"
[grid]
"model.adaptation" = ["off", "advise", "adopt"]
"""


def _spec(folder, text: str):
    path = write_spec(folder, text)
    (folder / "short.toml").write_text(SCENARIO)
    return path


@pytest.mark.slow
def test_a_campaign_varies_model_adaptation_on_a_dask_cluster_and_each_run_ran_as_its_row_says(tmp_path):
    from qtsd.recording.reader import read_run

    spec = _spec(tmp_path, GRID)
    out = tmp_path / "out"
    status, stdout, stderr, escaped = run_cli(["campaign", str(spec), "--out", str(out), "--workers", "2", "--logs"])
    assert status == 0 and escaped is None, (stderr, escaped)
    rows = table(out)
    assert [r["model.adaptation"] for r in rows] == ["off", "advise", "adopt"]
    assert all(r["status"] == "ok" for r in rows)
    assert "| run | model.adaptation | worst offset [mm] |" in (out / "summary.md").read_text()
    adopted = {}
    for r in rows:
        run = read_run(out / "runs" / f"{r['run_id']}.mcap")
        assert run.config.model.adaptation == r["model.adaptation"]  # the run's own configuration, as logged
        adopted[r["model.adaptation"]] = [e for e in run.events
                                          if e["kind"] == "adaptation" and e["detail"].startswith("adopted")]
        if r["model.adaptation"] == "off":
            assert all(c.get("model_gamma") is None for c in run.cycles)  # nothing estimated, nothing logged
    assert adopted["off"] == [] and adopted["advise"] == []
    assert len(adopted["adopt"]) >= 1 and 300.0 <= adopted["adopt"][0]["t_s"] <= 600.0


def test_a_misspelt_adaptation_in_the_grid_is_refused_before_any_run_naming_the_key_and_the_values(tmp_path):
    spec = load_spec(_spec(tmp_path, GRID.replace('"advise"', '"advice"')))
    with pytest.raises(ConfigError) as e:
        check_all(spec)
    said = str(e.value)
    assert '[grid] "model.adaptation" = "advice"' in said and "'off', 'advise' or 'adopt'" in said


def test_a_random_choice_of_adaptation_draws_among_its_strings(tmp_path):
    spec = load_spec(_spec(tmp_path, 'scenario = "short.toml"\nsamples = 40\nseed = 3\n'
                                     '[random]\n"model.adaptation" = { choice = ["off", "adopt"] }\n'))
    check_all(spec)  # every value of the choice is a valid configuration
    drawn = [run_params(spec, i)[0]["model.adaptation"] for i in range(spec.total_runs)]
    assert set(drawn) == {"off", "adopt"}
