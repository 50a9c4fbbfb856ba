"""`qtsd plot`: a PNG of a dry-run log, with faults, trips and alarms as shaded bands."""

import struct
import sys
from types import SimpleNamespace

import pytest

from qtsd.cli.main import main
from qtsd.config import Config
from qtsd.errors import QtsdError
from matplotlib.colors import to_rgb

from qtsd.tools.plot import BAND_COLOURS, bands, figure_of_run, plot_log
from qtsd.scenario import parse_scenario
from qtsd.sim.dry_run import run_scenario


def dry_run(tmp_path, events=()):
    path = tmp_path / "run.mcap"
    run_scenario(parse_scenario({"duration_s": 300.0, "event": list(events),
                                 "plant": {"sensor_noise_std_m": 0.0005}}), Config(), log_path=path)
    return path


def spans(ax):
    """(x_min, x_max) of each shaded band of an axes."""
    return [(p.get_x(), p.get_x() + p.get_width()) for p in ax.patches]  # axvspan: a Rectangle


@pytest.mark.slow
def test_a_dry_run_log_becomes_a_png_of_sensible_size(tmp_path, capsys):
    png = tmp_path / "run.png"
    assert main(["plot", str(dry_run(tmp_path)), "-o", str(png)]) == 0
    data = png.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    width, height = struct.unpack(">II", data[16:24])  # the IHDR chunk
    assert (width, height) == (1100, 1100)  # 11 x 11 inches at 100 dpi
    assert len(data) > 30_000  # four panels of curves, not an empty canvas
    assert f"wrote {png}" in capsys.readouterr().out


@pytest.mark.slow
def test_a_clean_run_has_no_bands_and_titled_panels_with_units(tmp_path):
    fig = plot_log(dry_run(tmp_path), tmp_path / "x.png")
    assert len(fig.axes) == 4
    assert all(not ax.patches for ax in fig.axes)
    assert [ax.get_ylabel() for ax in fig.axes] == ["level [mm]", "level [mm]", "flow [ml/s]", "disturbance [mm]"]
    assert "setpoints" in fig.axes[0].get_title() and "flow limits" in fig.axes[2].get_title()


@pytest.mark.slow
def test_a_fault_is_a_shaded_band_on_every_panel_where_it_happened(tmp_path):
    # The DAQ fails from 100 s to 120 s: the cycles at 100..116 s are faulty (4 s period).
    fig = plot_log(dry_run(tmp_path, [{"kind": "daq_error", "at_s": 100.0, "duration_s": 20.0}]), tmp_path / "x.png")
    for ax in fig.axes:
        # the fault's band (the daemon's safety layer may add an alarm band over the same time)
        assert {(round(a, 6), round(b, 6)) for a, b in spans(ax)} == {(100.0, 120.0)}
        red = to_rgb(BAND_COLOURS["fault"])
        assert any(tuple(p.get_facecolor()[:3]) == pytest.approx(red) for p in ax.patches)
    labels = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    assert "fault (1)" in labels


@pytest.mark.slow
def test_trip_and_alarm_events_and_fields_give_their_own_bands():
    cycles = [{"t_s": 4.0 * k, "levels_m": [0.1] * 4, "setpoint_m": [0.09, 0.07], "pump_flow_m3s": [8e-6, 7e-6],
               "mode": "auto", "alarms": ["h1 high"] if 5 <= k < 8 else []} for k in range(20)]
    events = [{"t_s": 40.0, "kind": "trip", "detail": "h2 above 0.19 m"},
              {"t_s": 52.0, "kind": "trip_cleared", "detail": ""}]
    run = SimpleNamespace(cycles=cycles, events=events, config=Config(), metadata={})
    assert bands(run) == {"fault": [], "trip": [(40.0, 52.0)], "alarm": [(20.0, 32.0)]}
    fig = figure_of_run(run)
    assert sorted(spans(fig.axes[2])) == [(20.0, 32.0), (40.0, 52.0)]


def test_without_matplotlib_the_error_says_how_to_install_it(tmp_path, monkeypatch):
    path = dry_run(tmp_path)
    monkeypatch.setitem(sys.modules, "matplotlib", None)
    with pytest.raises(QtsdError, match=r"pip install '\.\[plot\]' in the qtsd clone"):
        plot_log(path, tmp_path / "x.png")


@pytest.mark.slow
def test_a_manual_mode_log_shows_no_setpoint_it_did_not_track(tmp_path):
    from qtsd.identify import rehearse

    rehearse("drain-a2", tmp_path / "d.mcap", parse_scenario({}), Config())
    fig = plot_log(tmp_path / "d.mcap", tmp_path / "d.png")
    labels = [t.get_text() for t in fig.axes[0].get_legend().get_texts()]
    # the drain empties the tanks: the safety layer's low-level alarms are marked, as in a daemon's log
    assert [x for x in labels if not x.startswith("alarm")] == ["h2 measured", "h4 measured"]


@pytest.mark.parametrize("name, words", [("x.txt", "the extension .txt is no image format"),
                                         ("x", "it has no extension")])
def test_an_output_of_no_image_format_is_one_line_naming_the_extension(tmp_path, capsys, name, words):
    out = tmp_path / name
    assert main(["plot", str(tmp_path / "never-read.mcap"), "-o", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and words in err and str(out) in err
    assert ".png" in err and ".pdf" in err and ".svg" in err  # the formats it does write
    assert not out.exists()


def test_the_extension_names_the_format(tmp_path):
    svg = tmp_path / "run.svg"
    assert main(["plot", str(dry_run(tmp_path)), "-o", str(svg)]) == 0
    assert svg.read_text().lstrip().startswith("<?xml") and "<svg" in svg.read_text()[:2000]


@pytest.mark.slow
def test_the_output_models_estimate_is_drawn_on_the_levels_and_the_state_models_alone(tmp_path):
    """With observer.disturbance_model = "output" the estimate is C_d d (output_disturbance_m): before,
    the panel drew only B_d d, which is zero for that model, and showed a flat line."""
    from qtsd.config import parse_config

    scenario = parse_scenario({"duration_s": 300.0, "plant": {"gamma_a": 0.35, "gamma_b": 0.30,
                                                              "sensor_noise_std_m": 0.0}})
    # mixed: a state disturbance on T2 and T4, an output one on the h1 and h3 readings
    mixed = {"disturbance_matrix": [[0, 0], [1, 0], [0, 0], [0, 1]], "output_disturbance_matrix": [[1, 0], [0, 0], [0, 1], [0, 0]]}
    for model, on_levels in (("output", {"on h1", "on h2", "on h3", "on h4"}), ("mixed", {"on h1", "on h3"}),
                             ("state", set())):
        path = tmp_path / f"{model}.mcap"
        observer = {"disturbance_model": model, **(mixed if model == "mixed" else {})}
        run_scenario(scenario, parse_config({"observer": observer}), log_path=path)
        ax = plot_log(path, tmp_path / f"{model}.png").axes[3]
        dashed = {ln.get_label(): ln for ln in ax.get_lines() if ln.get_linestyle() == "--"}
        assert set(dashed) == on_levels
        if on_levels:
            assert max(abs(ln.get_ydata()).max() for ln in dashed.values()) > 0.5  # mm: the gamma mismatch
            assert "dashed on each level (C_d d)" in ax.get_title()
        else:
            assert "C_d d" not in ax.get_title()


def test_a_trip_band_ends_at_the_operators_reset_not_at_the_end_of_the_log(tmp_path):
    # A real log: T2 starts above its trip level (high_high:T2 latches), drains with its pumps stopped,
    # the operator resets the trip (qtsd ctl reset T2) and the run goes on for a while
    from qtsd.control import build_controller
    from qtsd.recording.reader import read_run
    from qtsd.recording.writer import Recorder
    from drivers import make_driver
    from qtsd.runtime.clock import VirtualClock
    from qtsd.runtime.runner import dry_runner

    config = Config()
    scenario = parse_scenario({"duration_s": 2000.0, "plant": {"initial_levels_m": [0.10, 0.197, 0.05, 0.03]}})
    clock = VirtualClock(config.controller.period_s)
    driver = make_driver(config, scenario, clock, kind="sim")
    driver.open()
    path = tmp_path / "trip.mcap"
    with Recorder(path, 0, {"config": config.model_dump_json()}) as rec:
        runner = dry_runner(config, driver, build_controller(config), clock, rec, scenario)
        below = config.safety.trip_level_m[1] - config.safety.trip_deadband_m
        runner.run(20)  # nobody at the console for 80 s
        while runner.last_record is None or runner.last_record["levels_m"][1] > below - 0.002:
            runner.run(runner.k + 1)
        reset_at = runner.t_s
        assert runner.operator.handle({"cmd": "reset", "tank": "T2"})["ok"]
        runner.run(runner.k + 50)
    run = read_run(path)
    trips = bands(run)["trip"]
    assert reset_at >= 76.0 and trips == [(0.0, reset_at + 4.0)]  # the cycle after the reset is the first without it
    assert run.cycles[-1]["t_s"] > trips[0][1] + 150  # and the log went on well past it


@pytest.mark.slow
def test_no_legend_hides_a_trace_of_a_log_whose_traces_fill_their_panels(tmp_path):
    # A fault, a trip band and alarms: the first panel's legend has the most entries; the levels, the flow
    # limits and the pumps' steps run across the whole width of their panels.
    from helpers.figures import hidden_points, legends

    log = dry_run(tmp_path, [{"kind": "daq_error", "at_s": 100.0, "duration_s": 20.0},
                             {"kind": "sensor_bias", "at_s": 150.0, "channel": 1, "bias_m": 0.015}])
    fig = plot_log(log, tmp_path / "x.png")
    assert len(legends(fig)) == 4  # every panel keeps its legend
    assert hidden_points(fig) == []
