"""observer.disturbance_model (issue 12): state, input, output and mixed, each offset-free on h2 and h4.

The conditions are those of Pannocchia & Rawlings, "Disturbance models for
offset-free model-predictive control", AIChE J. 49(2), 2003 (Lemma 1: the
augmented model is detectable iff (A, C) is detectable and
rank [[I - A, -B_d], [C, C_d]] = n + n_d; Corollary: n_d <= p; offset-free
with n_d = p) and Maeder, Borrelli & Morari, "Linear offset-free model
predictive control", Automatica 45, 2009 (the same conditions, Lemma 1 and
Theorem 4). The runs are noise-free, so the signed mean of the true level is
the offset itself (the paper's Table II figure).
"""

from __future__ import annotations

import tomllib
from pathlib import Path

import numpy as np
import pytest

from qtsd.config import parse_config
from qtsd.control import build_controller
from qtsd.control.model import offset_free_conditions
from qtsd.errors import ConfigError, DesignError
from qtsd.sim.dry_run import run_scenario
from qtsd.scenario import Scenario, load_scenario

SCENARIOS = Path(__file__).resolve().parents[2] / "config" / "scenarios"


def table2_noise_free() -> Scenario:
    text = tomllib.loads((SCENARIOS / "paper-table2.toml").read_text())
    text["plant"]["sensor_noise_std_m"] = 0.0
    return Scenario.model_validate(text)


# The second mismatch: gamma 0.35/0.30 under the 0.25/0.25 model, three reachable setpoints
# (each inside `qtsd check`'s feasible map), 800 s each, noise-free.
GAMMA_MISMATCH = load_scenario(SCENARIOS / "gamma-mismatch.toml")

# mixed: state disturbances on T1 and T3 (the tanks no output sees directly), output disturbances on h2, h4.
MIXED = {"disturbance_model": "mixed",
         "disturbance_matrix": [[1, 0, 0, 0], [0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 0, 0]],
         "output_disturbance_matrix": [[0, 0, 0, 0], [0, 0, 1, 0], [0, 0, 0, 0], [0, 0, 0, 1]]}


def observer(model: str) -> dict:
    return MIXED if model == "mixed" else {"disturbance_model": model}


@pytest.mark.slow
@pytest.mark.parametrize("model, scenario", [
    (model, scenario) for model in ("state", "input", "output") for scenario in (table2_noise_free(), GAMMA_MISMATCH)
] + [("mixed", GAMMA_MISMATCH)], ids=lambda v: v if isinstance(v, str) else f"{v.duration_s:.0f}s")
def test_each_disturbance_model_ends_within_a_tenth_of_a_millimetre(model, scenario):
    summary = run_scenario(scenario, parse_config({"observer": observer(model)}), "mpc")
    assert summary.worst_level_violation_m == 0.0 and summary.failed_solves == 0
    segments = summary.segments
    if model == "output" and scenario.duration_s == 1500.0:
        # Not settled after Table II's first 500 s (measured: -0.32 mm on h2), see the next test.
        assert abs(segments[0].offset_h2_m) > 1e-4
        segments = segments[1:]
    for g in segments:
        assert abs(g.offset_h2_m) < 1e-4 and abs(g.offset_h4_m) < 1e-4, (model, g)


def test_the_output_model_settles_slowly_because_its_observer_keeps_the_plants_slow_poles():
    """Why Table II's first segment is too short for the output model (docs/model.md, "Design decisions").

    With y = C x + d the observer can tell a state from an output disturbance only by the plant's own
    dynamics, so its slowest poles are the plant's open-loop ones (the eigenvalues of A, computed here).
    """
    slowest_plant = np.max(np.abs(np.linalg.eigvals(build_controller(parse_config({}), "mpc").model.A)))
    radius = {m: np.max(np.abs(build_controller(parse_config({"observer": observer(m)}), "mpc")
                                .observer_design.poles)) for m in ("state", "input", "output")}
    assert radius["output"] == pytest.approx(slowest_plant, abs=0.01)
    assert radius["state"] < slowest_plant - 0.1 and radius["input"] < slowest_plant - 0.1


def _linear_run(ctl, setpoint, *, pump_bias=np.zeros(2), sensor_bias_mm=np.zeros(4), cycles=300):
    """The controller on its own linear model, with a flow added at the pumps or a bias on the sensors."""
    m = ctl.model
    x = m.x_from_levels(m.operating_levels_m + np.array([0.004, 0.002, -0.003, -0.002]))
    for _ in range(cycles):
        res = ctl.step(m.levels_from_x(x + sensor_bias_mm), setpoint)
        x = m.A @ x + m.B @ (m.u_from_flows(res.flows_m3s) + pump_bias)
    return x, ctl.step(m.levels_from_x(x + sensor_bias_mm), setpoint)


def test_input_model_estimates_the_flow_lost_at_each_pump():
    ctl = build_controller(parse_config({"observer": {"disturbance_model": "input"}}), "mpc")
    m, w = ctl.model, np.array([0.5, -0.3])  # ml/s, unknown to the controller
    x, res = _linear_run(ctl, (0.100, 0.072), pump_bias=w)
    # B_d = B: the estimated disturbance on each tank is B w, and the true h2, h4 sit at the setpoint.
    np.testing.assert_allclose(res.disturbance_m * 1e3, m.B @ w, atol=1e-6)
    assert m.levels_from_x(x)[[1, 3]] == pytest.approx((0.100, 0.072), abs=1e-6)


def test_output_model_takes_a_sensor_bias_for_an_output_disturbance():
    ctl = build_controller(parse_config({"observer": {"disturbance_model": "output"}}), "mpc")
    m, bias = ctl.model, np.array([1.5, -2.0, 0.8, 1.2])  # mm on each transmitter
    # 900 cycles: this observer's slowest pole is the plant's 0.977 (see below)
    x, res = _linear_run(ctl, (0.100, 0.072), sensor_bias_mm=bias, cycles=900)
    np.testing.assert_allclose(res.output_disturbance_m * 1e3, bias, atol=1e-6)
    np.testing.assert_allclose(res.disturbance_m, 0.0, atol=1e-12)
    # The estimate is of the measured levels, and the measured h2, h4 are held at the setpoint (the
    # controller cannot tell a biased sensor from a level that is off: the true ones are off by the bias).
    np.testing.assert_allclose(res.estimate_m, m.levels_from_x(x + bias), atol=1e-9)
    assert m.levels_from_x(x + bias)[[1, 3]] == pytest.approx((0.100, 0.072), abs=1e-6)


@pytest.mark.parametrize("model", ["input", "output", "mixed"])
def test_a_controller_resumed_from_a_logged_cycle_continues_bit_for_bit(model):
    """What a replay of part of a log does: the record's B_d d and C_d d give d back exactly."""
    config = parse_config({"observer": observer(model)})
    a, b = build_controller(config, "mpc"), build_controller(config, "mpc")
    levels, setpoint = np.array([0.125, 0.096, 0.088, 0.070]), (0.100, 0.072)
    for k in range(20):
        res = a.step(levels + 1e-4 * k, setpoint)
    b.resume_from(res.estimate_m, res.disturbance_m, res.flows_m3s, setpoint,
                  output_disturbance_m=res.output_disturbance_m)
    np.testing.assert_allclose(b.observer.z, a.observer.z, rtol=0, atol=1e-9)
    np.testing.assert_allclose(b.step(levels, setpoint, res.flows_m3s).flows_m3s,
                               a.step(levels, setpoint, res.flows_m3s).flows_m3s, rtol=0, atol=1e-15)


# --- the conditions, checked at start in one line -------------------------------------


@pytest.mark.parametrize("observer_section, needle", [
    # a state disturbance and an output disturbance in the same column of two identical ones: rank 7 < 8
    ({"disturbance_model": "mixed",
      "disturbance_matrix": [[1, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1], [0, 0, 0, 0]],
      "output_disturbance_matrix": [[0, 0, 0, 0], [0, 0, 0, 0], [0, 0, 0, 0], [1, 1, 0, 0]]},
     "rank [[A - I, B_d], [C, C_d]] = 7 < n + n_d = 8"),
    ({"disturbance_matrix": [[1, 0, 0], [0, 1, 0], [0, 0, 1], [0, 0, 0]]}, "needs n_d = p"),
    ({"disturbance_matrix": [[1, 0, 0, 0, 1]] * 4}, "more than the p = 4 measured levels"),
])
def test_a_disturbance_model_that_breaks_a_condition_is_refused_naming_it(observer_section, needle):
    with pytest.raises(DesignError) as e:
        build_controller(parse_config({"observer": observer_section}), "mpc")
    assert needle in str(e.value) and "\n" not in str(e.value)


@pytest.mark.parametrize("observer_section, needle", [
    ({"disturbance_model": "input", "disturbance_matrix": [[1.0]] * 4}, "not 'input'"),
    ({"output_disturbance_matrix": [[1.0]] * 4}, "is for disturbance_model = 'mixed'"),
    ({"disturbance_model": "mixed", "disturbance_matrix": [[1.0]] * 4}, "needs disturbance_matrix and output"),
    ({"disturbance_model": "mixed", "disturbance_matrix": [[1.0]] * 4,
      "output_disturbance_matrix": [[1.0, 0.0]] * 4}, "both must have n_d columns"),
    ({"disturbance_model": "outputs"}, "disturbance_model"),
    ({"disturbance_model": "input", "design": "poles", "poles": [0.5] * 8}, "poles must have 6 entries"),
])
def test_a_malformed_disturbance_model_is_one_config_error(observer_section, needle):
    with pytest.raises(ConfigError) as e:
        parse_config({"observer": observer_section})
    assert needle in str(e.value)


def test_the_output_model_of_an_integrating_plant_is_not_detectable():
    """P&R 2003 (Section 3): an output disturbance on an integrating state cannot be told from it."""
    A, C = np.array([[1.0]]), np.array([[1.0]])
    failed = [c.name for c in offset_free_conditions(A, C, np.zeros((1, 1)), np.eye(1), (0,)) if not c.passed]
    assert failed == ["rank [[A - I, B_d], [C, C_d]] = n + n_d"]
    # The same plant with an input-like (state) disturbance passes every condition.
    assert all(c.passed for c in offset_free_conditions(A, C, np.eye(1), np.zeros((1, 1)), (0,)))


def test_an_undetectable_plant_fails_detectability():
    """An unstable mode no output sees (PBH test, |lambda| >= 1) can have no stable observer."""
    A, C = np.diag([1.2, 0.5]), np.array([[0.0, 1.0]])
    names = [c.name for c in offset_free_conditions(A, C, np.array([[0.0], [1.0]]), np.zeros((1, 1)), (0,))
             if not c.passed]
    assert "(A, C) detectable" in names


@pytest.mark.parametrize("value, ok", [(1001.0, False), (1000.0, True)])
def test_the_output_disturbance_matrix_has_the_documented_bounds(value, ok):
    """docs/configuration.md, the bounds: entries within +-1000, like disturbance_matrix."""
    section = {"disturbance_model": "mixed", "disturbance_matrix": [[1, 0, 0, 0]] * 4,
               "output_disturbance_matrix": [[value, 0, 0, 0]] * 4}
    if ok:
        assert parse_config({"observer": section}).observer.output_disturbance_matrix[0][0] == value
    else:
        with pytest.raises(ConfigError, match=r"observer\.output_disturbance_matrix"):
            parse_config({"observer": section})
