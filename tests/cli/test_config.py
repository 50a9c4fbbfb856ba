"""qtsd.config and `qtsd check`: defaults, example files, and every refusal as one line.

Defaults are compared with the paper (Table I, eq. (12), the 4 s sampling of
ERRATA.md). Bad files go through the CLI as a user would run it: exit
status 2, exactly one "qtsd check:" line on stderr (several wrong keys: the
count and the first few), never a traceback.
"""

from pathlib import Path

import pytest

from qtsd.cli.main import main
from qtsd.config import Config, load_config, parse_config
from qtsd.errors import ConfigError

CONFIG_DIR = Path(__file__).resolve().parents[2] / "config"


def run_check(capsys, path):
    status = main(["check", str(path)])
    out, err = capsys.readouterr()
    return status, out, err


def assert_one_error(status, err):
    assert status == 2
    assert "Traceback" not in err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("qtsd check: "), err
    return err


def write(tmp_path, text, name="bad.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


# --- defaults and the example files --------------------------------------------


def test_defaults_are_the_papers_rig():
    c = Config()
    assert c.model.tank_areas_m2 == [0.0033] * 4
    assert c.model.outlet_areas_m2 == [8.5e-6, 6.0e-6, 8.5e-6, 6.7e-6]
    assert (c.model.gamma_a, c.model.gamma_b) == (0.25, 0.25)
    assert c.model.gravity_m_s2 == 9.8
    assert c.model.operating_flows_m3s == [8.33e-6, 7.5e-6]
    assert (c.limits.level_min_m, c.limits.level_max_m) == (0.02, 0.19)
    assert (c.limits.flow_min_m3s, c.limits.flow_max_m3s) == (4.15e-6, 13.85e-6)
    assert c.controller.period_s == 4.0
    assert load_config(None) == c
    assert parse_config({}) == c  # an empty file is the paper's rig


def test_sim_toml_spells_out_the_defaults():
    # sim.toml says every key is optional and equal to its default.
    assert load_config(CONFIG_DIR / "sim.toml") == Config()


def test_lab_toml_loads():
    c = load_config(CONFIG_DIR / "lab.toml")
    assert c.controller.period_s == 4.0
    assert c.observer.measurement_noise_std_m == 1.5e-3


@pytest.mark.parametrize("name", ["sim.toml", "lab.toml"])
def test_check_prints_operating_point_and_poles(capsys, name):
    status, out, err = run_check(capsys, CONFIG_DIR / name)
    assert status == 0, err
    assert err == ""
    # ERRATA.md's steady state at Table I: (0.1211, 0.0935, 0.0899, 0.0675) m.
    for level in ("0.1211", "0.0935", "0.0899", "0.0675"):
        assert level in out
    assert "poles" in out


def test_check_without_a_file_uses_the_builtin_rig(capsys):
    assert main(["check"]) == 0
    assert "0.0935" in capsys.readouterr().out


# --- files that are not a valid configuration ------------------------------------


def test_unknown_key_is_named(tmp_path, capsys):
    status, _, err = run_check(capsys, write(tmp_path, "[controller]\nhorizonn = 10\n"))
    assert "controller.horizonn" in assert_one_error(status, err)


@pytest.mark.parametrize(
    "text, key, value",
    [
        ("[controller]\nhorizon = 0\n", "controller.horizon", "0"),
        ('[controller]\nhorizon = "ten"\n', "controller.horizon", "ten"),
        ("[controller]\nperiod_s = -1.0\n", "controller.period_s", "-1.0"),
        ("[model]\ngamma_a = 1.5\n", "model.gamma_a", "1.5"),
        ('[controller]\nkind = "pid"\n', "controller.kind", "pid"),
        ("[model]\ntank_areas_m2 = [0.0033, 0.0033, 0.0033]\n", "model.tank_areas_m2", "0.0033"),
    ],
)
def test_wrong_value_names_key_and_value(tmp_path, capsys, text, key, value):
    status, _, err = run_check(capsys, write(tmp_path, text))
    assert_one_error(status, err)
    assert key in err and value in err


def test_limits_out_of_order_are_refused(tmp_path, capsys):
    status, _, err = run_check(capsys, write(tmp_path, "[limits]\nlevel_min_m = 0.2\nlevel_max_m = 0.1\n"))
    assert "level_min_m" in assert_one_error(status, err)


def test_several_errors_give_one_line_with_the_count(tmp_path, capsys):
    status, _, err = run_check(capsys, write(tmp_path, "[controller]\nperiod_s = -1.0\n[foo]\nx = 1\n"))
    assert_one_error(status, err)
    assert "2 problems" in err and "controller.period_s" in err and "`foo`" in err


def test_malformed_toml(tmp_path, capsys):
    path = write(tmp_path, "[controller\nhorizon = 3\n")
    status, _, err = run_check(capsys, path)
    assert_one_error(status, err)
    assert str(path) in err and "TOML" in err


def test_missing_file(tmp_path, capsys):
    path = tmp_path / "nope.toml"
    status, _, err = run_check(capsys, path)
    assert "no such file" in assert_one_error(status, err)


def test_directory_instead_of_file(tmp_path, capsys):
    status, _, err = run_check(capsys, tmp_path)
    assert "directory" in assert_one_error(status, err)


def test_parse_config_raises_config_error_not_pydantic():
    with pytest.raises(ConfigError, match="controller.horizon"):
        parse_config({"controller": {"horizon": 0}})


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
@pytest.mark.parametrize(
    "text",
    [
        "[controller]\nperiod_s = inf\n",
        "[model]\ntank_areas_m2 = [inf, 0.0033, 0.0033, 0.0033]\n",
        "[observer]\ndisturbance_matrix = [[1, 0, 0, nan], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]\n",
        "[limits]\nflow_max_m3s = inf\n",
    ],
    ids=["period-inf", "area-inf", "bd-nan", "flow-max-inf"],
)
def test_non_finite_numbers_are_refused(tmp_path, capsys, text):
    status, _, err = run_check(capsys, write(tmp_path, text))
    assert_one_error(status, err)


# --- configurations that cannot give an offset-free controller ----------------------


@pytest.mark.parametrize(
    "text, expected",
    [
        # 3e-6 m^3/s is below the 4.15e-6 pump minimum of eq. (12).
        ("[model]\noperating_flows_m3s = [3e-6, 7.5e-6]\n", "outside the flow limits"),
        # 13 ml/s each: h2 = (13/6)^2 / 19.6 = 0.24 m, above the 0.19 m limit.
        ("[model]\noperating_flows_m3s = [13e-6, 13e-6]\n", "leave the level limits"),
        # gamma_a + gamma_b = 1: both outputs get the same mix of the pumps.
        ("[model]\ngamma_a = 0.5\ngamma_b = 0.5\n", "singular"),
        ("[model]\ngamma_a = 0.6\ngamma_b = 0.4\n", "singular"),
        (
            "[observer]\ndisturbance_matrix = [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 0]]\n",
            "Proposition 1",
        ),
        ("[observer]\ndisturbance_matrix = [[1, 0, 0], [0, 1, 0], [0, 0, 1], [0, 0, 0]]\n", "n_d = p"),
        (
            '[observer]\ndesign = "poles"\npoles = [0.5, 0.55, 0.6, 0.65, 0.7, 0.75, 0.8, 1.2]\n',
            "unit circle",
        ),
        ('[observer]\ndesign = "poles"\n', "needs poles"),
        ('[observer]\ndesign = "poles"\npoles = [0.5, 0.6]\n', "8 entries"),
    ],
    ids=["flows-low", "levels-high", "gamma-0.5-0.5", "gamma-0.6-0.4", "bd-zero-column", "bd-3-columns",
         "pole-outside", "poles-missing", "poles-too-few"],
)
def test_design_refusals(tmp_path, capsys, text, expected):
    status, out, err = run_check(capsys, write(tmp_path, text))
    assert expected in assert_one_error(status, err)
    assert "configuration valid" not in out


def test_singular_split_message_names_the_cause(tmp_path, capsys):
    status, _, err = run_check(capsys, write(tmp_path, "[model]\ngamma_a = 0.5\ngamma_b = 0.5\n"))
    assert "gamma_a + gamma_b = 1" in assert_one_error(status, err)


def test_placeable_poles_are_accepted(tmp_path, capsys):
    text = '[observer]\ndesign = "poles"\npoles = [0.5, 0.55, 0.6, 0.65, 0.7, 0.75, 0.8, 0.85]\n'
    status, out, err = run_check(capsys, write(tmp_path, text))
    assert status == 0, err
    assert "observer (poles) poles" in out and "0.8500" in out


def test_empty_disturbance_matrix_is_refused(tmp_path, capsys):
    status, _, err = run_check(capsys, write(tmp_path, "[observer]\ndisturbance_matrix = [[], [], [], []]\n"))
    assert_one_error(status, err)


def test_operating_point_above_the_tank_top_is_refused(tmp_path, capsys):
    status, _, err = run_check(capsys, write(tmp_path, "[model]\ntank_height_m = 0.10\n"))
    assert_one_error(status, err)


# --- issue 10: tracebacks and accepted nonsense ------------------------------------
# Each case failed on the code before the strict configuration: a traceback (exit 1) or a run.

POLY_302 = "[" + ", ".join(["0.0", "0.01"] + ["0.0"] * 300) + "]"


@pytest.mark.parametrize(
    "text, named",
    [
        # tracebacks
        ("[controller]\nperiod_s = 1e300\n", "controller.period_s"),  # LinAlgError in the discretisation
        (f"[sensors]\nlevel_polynomial_ma_to_m = [{POLY_302}, [], [], []]\n",  # OverflowError: 20.5**301
         "sensors.level_polynomial_ma_to_m.0"),
        ("[controller]\nflow_scale_m3s = 1e-320\n", "controller.flow_scale_m3s"),  # R = 1/scale^2 = inf
        ("[controller]\nflow_scale_m3s = 1e-200\n", "controller.flow_scale_m3s"),  # OverflowError
        ("[controller]\nlevel_error_scale_m = [1e-200, 0.002, 0.01, 0.002]\n", "controller.level_error_scale_m.0"),
        ("[observer]\nprocess_noise_std_m = 1e200\n", "observer.process_noise_std_m"),  # OverflowError
        # accepted nonsense
        ("[service]\ninitial_setpoint_m = [5, 5]\n", "service.initial_setpoint_m"),
        ("[pumps]\nzero_flow_voltage_v = [10, 10]\n", "zero_flow_voltage_v"),
        ("[controller]\nperiod_s = true\n", "controller.period_s"),
        ('[controller]\nperiod_s = "4"\n', "controller.period_s"),
        ('[recorder]\nfsync = "yes"\n', "recorder.fsync"),
        ("[recorder]\nfsync = 1\n", "recorder.fsync"),
        ("[controller]\nhorizon = 30.0\n", "controller.horizon"),  # a float is not a count
        ("[sensors]\nlevel_at_4ma_m = [0.25, 0.0, 0.0, 0.0]\nlevel_at_20ma_m = [0.01, 0.25, 0.25, 0.25]\n",
         "level_at_20ma_m"),  # inverted transmitter calibration
        ("[safety]\nstall_s = 1e-9\n", "safety.stall_s"),  # every cycle would be in the safe state
        ("[safety]\nstall_s = 5.0\n", "safety.stall_s"),  # longer than the 4 s period
        ('[driver]\nkind = "adam"\nsafe_output_v = [1e9, -1e9]\n', "driver.safe_output_v"),
        ('[driver]\nkind = "adam"\nsafe_output_v = [6.0, 0.0]\n', "driver.safe_output_v"),  # above output_max_v
        ("[controller]\nhorizon = 5\ncontrol_horizon = 10\n", "control_horizon"),
        ("[model]\noutlet_areas_m2 = [0.004, 6e-6, 8.5e-6, 6.7e-6]\n", "outlet_areas_m2"),  # hole wider than tank
        ("[pumps]\nflow_per_volt_m3s = [1e-7, 4e-6]\n", "pump A"),  # 0.45 ml/s at 5 V: below the 4.15 minimum
    ],
    ids=["period-1e300", "polynomial-302", "flow-scale-1e-320", "flow-scale-1e-200", "level-scale-1e-200",
         "process-noise-1e200", "initial-setpoint-5m", "zero-flow-10V", "period-true", "period-string",
         "fsync-string", "fsync-int", "horizon-float", "calibration-inverted", "stall-1e-9", "stall-over-period",
         "adam-safe-1e9", "adam-safe-above-range", "control-horizon-over-horizon", "hole-wider-than-tank",
         "pump-too-weak"],
)
def test_bad_values_are_one_line_naming_the_key(tmp_path, capsys, text, named):
    status, out, err = run_check(capsys, write(tmp_path, text))
    assert named in assert_one_error(status, err)
    assert "configuration valid" not in out


def test_a_long_period_names_period_s_and_its_bound_not_gamma(tmp_path, capsys):
    # Before: "(A, B) is not controllable at the operating point (check gamma_a, gamma_b)".
    status, _, err = run_check(capsys, write(tmp_path, "[controller]\nperiod_s = 1e6\n"))
    assert_one_error(status, err)
    assert "controller.period_s" in err and "3600" in err and "gamma" not in err


def test_the_initial_setpoint_is_refused_by_the_sockets_own_rule(tmp_path, capsys):
    # The socket's `setpoint` command (qtsd/runtime/commands.py) refuses through physics.setpoint_feasible;
    # the configuration gives the same reason. (0.18, 0.03) is within the level limits but not a steady state.
    from qtsd.plant.physics import setpoint_feasible

    config = Config()
    why = setpoint_feasible(0.18, 0.03, config.model.tanks(), config)
    assert why is not None
    status, _, err = run_check(capsys, write(tmp_path, "[service]\ninitial_setpoint_m = [0.18, 0.03]\n"))
    assert why in assert_one_error(status, err)


def test_a_feasible_initial_setpoint_and_integer_floats_are_accepted(tmp_path, capsys):
    # TOML writes `period_s = 4` (an integer, toml.io v1.0.0 "Integer"); it is a valid float.
    text = "[controller]\nperiod_s = 4\n[service]\ninitial_setpoint_m = [0.0935, 0.0675]\n"
    status, out, err = run_check(capsys, write(tmp_path, text))
    assert status == 0, err
    assert "period 4 s" in out


def test_deep_nesting_is_refused_before_parsing(tmp_path, capsys):
    # tomllib recurses once per level: 5000 levels was a RecursionError traceback.
    status, _, err = run_check(capsys, write(tmp_path, "x = " + "[" * 5000 + "]" * 5000 + "\n"))
    assert "nested 5000 deep" in assert_one_error(status, err)


def test_brackets_inside_strings_and_comments_are_not_nesting(tmp_path, capsys):
    text = ('# [[[[[[[[[[[[[[[[[[[[[[[[\n[service]\nsocket_path = "/tmp/[[[[[[[[[[[[[[[[[[[[[[.sock"\n'
            "socket_group = '{{{{{{{{{{{{{{{{{{{{{{{{{{'\n")
    status, out, err = run_check(capsys, write(tmp_path, text))
    assert status == 0, err


@pytest.mark.slow
def test_an_oversized_file_is_refused_by_its_size(tmp_path, capsys):
    # A 35 MB configuration made a 44 MB error message in 30 s and 900 MB of memory.
    path = tmp_path / "huge.toml"
    path.write_text("[model]\ntank_areas_m2 = [" + "0.0033, " * 4_500_000 + "]\n")
    status, _, err = run_check(capsys, path)
    assert "bytes" in assert_one_error(status, err)
    assert len(err) < 300


def test_many_problems_give_the_count_and_the_first_few(tmp_path, capsys):
    # 10,000 unknown keys within the size limit: one short line, the count and the first three.
    text = "[model]\n" + "".join(f"bogus_{k} = 1\n" for k in range(10_000))
    status, _, err = run_check(capsys, write(tmp_path, text))
    assert_one_error(status, err)
    assert "10000 problems" in err and "and 9997 more" in err and len(err) < 400
    assert "model.bogus_0" in err and "model.bogus_2`" in err and "model.bogus_3`" not in err


@pytest.mark.parametrize("command", [["check"], ["sim", "--config"], ["sim"]])
def test_a_fifo_is_refused_instead_of_hanging(tmp_path, capsys, command):
    import os

    fifo = tmp_path / "config.toml"
    os.mkfifo(fifo)  # nobody writes to it: opening it for reading blocked the tools forever
    status = main([*command, str(fifo)])
    err = capsys.readouterr().err
    assert status == 2 and "not a regular file" in err and len(err.strip().splitlines()) == 1


def test_not_utf8_is_one_line(tmp_path, capsys):
    path = tmp_path / "bin.toml"
    path.write_bytes(b"\xff\xfe[controller]\n")
    status, _, err = run_check(capsys, path)
    assert "not valid TOML" in assert_one_error(status, err)


def test_replay_with_a_bad_config_is_one_line(tmp_path, capsys):
    # `qtsd replay --config` with the 302-coefficient polynomial was an OverflowError traceback.
    scenario = write(tmp_path, "duration_s = 40.0\n", "short.toml")
    log = tmp_path / "run.mcap"
    assert main(["sim", str(scenario), "--log", str(log)]) == 0
    capsys.readouterr()
    bad = write(tmp_path, f"[sensors]\nlevel_polynomial_ma_to_m = [{POLY_302}, [], [], []]\n")
    status = main(["replay", str(log), "--config", str(bad)])
    err = capsys.readouterr().err
    assert status == 2 and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1 and "level_polynomial_ma_to_m" in err


# One value just outside each bound of the bounds table (docs/configuration.md, "Configuration reference"),
# and one just inside, so that the table and the code cannot drift apart.
BOUNDS = [
    ("model", "tank_areas_m2", [0.0033] * 3 + [9e-6], [0.0033] * 3 + [1.0]),
    ("model", "outlet_areas_m2", [8.5e-6, 6e-6, 8.5e-6, 5e-10], [8.5e-6, 6e-6, 8.5e-6, 1e-9]),
    ("model", "gravity_m_s2", 31, 30),
    ("model", "tank_height_m", 10.5, None),
    ("limits", "flow_max_m3s", 1.1e-3, None),
    ("controller", "period_s", 0.09, 0.1),
    ("controller", "period_s", 3601, 3600),
    ("controller", "horizon", 201, 200),
    ("controller", "level_error_scale_m", [0.01, 0.002, 0.01, 9e-6], [0.01, 0.002, 0.01, 1e-5]),
    ("controller", "flow_scale_m3s", 9e-10, 1e-9),
    ("controller", "flow_change_scale_m3s", 1.1e-3, None),
    ("controller", "level_limit_penalty_per_m", 1.1e12, 1e12),
    ("controller", "level_limit_penalty_per_m", 0.9, None),
    ("observer", "measurement_noise_std_m", 9e-8, 1e-7),
    ("observer", "disturbance_noise_std_m", 1.1, 1.0),
    ("sensors", "shunt_resistance_ohm", 10001, 10000),
    ("sensors", "level_polynomial_ma_to_m", [[-0.0625, 0.015625] + [0.0] * 7, [], [], []],
     [[-0.0625, 0.015625] + [0.0] * 6, [], [], []]),
    ("pumps", "output_max_v", 10.5, 10),
    ("pumps", "flow_per_volt_m3s", [4e-6, 1.1e-3], None),
    ("safety", "stall_s", 0.049, 0.05),
    ("safety", "stall_s", 4.1, 4.0),
    ("safety", "reopen_backoff_s", [1.0, 3601], [1.0, 3600]),
    ("safety", "stuck_cycles", 1_000_001, 1_000_000),
    ("safety", "divergence_m", 1.1, 1.0),
    ("service", "client_idle_s", 86401, 86400),
    ("recorder", "rotate_interval_s", 0.5, 1.0),
    ("recorder", "rotate_size_bytes", (1 << 40) + 1, None),
]


@pytest.mark.parametrize("section, key, outside, inside", BOUNDS,
                         ids=[f"{s}.{k}={o}"[:60] for s, k, o, _ in BOUNDS])
def test_each_documented_bound_is_enforced(section, key, outside, inside):
    with pytest.raises(ConfigError, match=rf"{section}\.{key}"):
        parse_config({section: {key: outside}})
    if inside is not None:
        assert getattr(getattr(parse_config({section: {key: inside}}), section), key) == inside


def test_a_device_is_refused_as_not_a_regular_file(capsys):
    # /dev/null reads as an empty file, which would be the built-in rig: a mistake, not a configuration.
    status, _, err = run_check(capsys, "/dev/null")
    assert "not a regular file" in assert_one_error(status, err)
