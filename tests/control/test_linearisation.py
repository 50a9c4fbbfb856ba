"""model.linearisation = "target": successive linearisation, its bumpless switch, and its Riccati solver.

The plant is eq. (1) through qtsd.plant.physics.integrate with the model's own parameters (the
"perfect-model plant" of issue 12), or qtsd sim's dry run. The step of issue 12 goes from the
operating point (93.5/67.5 mm) to 142.5/100 mm, where h1 settles at 185 mm, 5 mm under the
0.19 m level limit of eq. (12). The Riccati solutions are compared with scipy's QZ solver.
"""

import numpy as np
import pytest
from scipy.linalg import solve_discrete_are

from qtsd.config import parse_config
from qtsd.control import OffsetFreeMpc
from qtsd.control.controller import weights_from_config
from qtsd.control.model import build_linear_model, linear_model_at
from qtsd.control.observer import augmented
from qtsd.control.riccati import solve_dare
from qtsd.errors import ConfigError
from qtsd.plant.physics import discretise, integrate, level_derivatives, linearise, steady_state_levels
from qtsd.sim.dry_run import run_scenario
from qtsd.scenario import parse_scenario

START = [0.1211, 0.0935, 0.0899, 0.0675]  # eq. (5) at the operating flows (ERRATA.md)
FAR = (0.1425, 0.100)


def far_step(linearisation, noise_m=0.0):
    config = parse_config({"model": {"linearisation": linearisation}})
    scenario = parse_scenario({
        "duration_s": 1500.0, "seed": 1,
        "plant": {"initial_levels_m": START, "sensor_noise_std_m": noise_m},
        "setpoint": [{"at_s": 0.0, "h2_m": 0.0935, "h4_m": 0.0675}, {"at_s": 100.0, "h2_m": FAR[0], "h4_m": FAR[1]}]})
    return run_scenario(scenario, config)


@pytest.fixture(scope="module")
def steps():
    return {lin: far_step(lin) for lin in ("fixed", "target")}


@pytest.mark.slow
def test_the_far_step_has_a_lower_iae_and_keeps_the_level_limit(steps):
    fixed, target = steps["fixed"].segments[1], steps["target"].segments[1]
    iae = {k: s.segments[1].iae_h2_m_s + s.segments[1].iae_h4_m_s for k, s in steps.items()}
    assert iae["target"] < iae["fixed"]
    assert target.iae_h4_m_s < fixed.iae_h4_m_s
    # The fixed model underestimates h1 there and lets it pass 0.19 m; the re-linearised one does not.
    assert steps["fixed"].worst_level_violation_m > 1e-4
    assert steps["target"].worst_level_violation_m == 0.0
    assert abs(target.offset_h2_m) < 1e-5 and abs(target.offset_h4_m) < 1e-5


def test_no_slow_oscillation_after_the_far_step(steps):
    """From 200 s after the step both outputs stay within 0.05 mm; the fixed model is still swinging."""
    def worst(summary):
        late = summary.times_s >= 300.0
        return np.max(np.abs(summary.true_levels_m[late][:, [1, 3]] - np.array(FAR)))
    assert worst(steps["target"]) < 5e-5
    assert worst(steps["fixed"]) > 1e-4


def ramp(ctl, plant, cycles=320):
    """A slow setpoint ramp from the operating point (flows never at a limit): what each step did."""
    h, rows = np.array(START), []
    for k in range(cycles):
        sp = (0.0935 + min(k, 250) * 1e-4, 0.0675 + min(k, 250) * 5e-5)
        res = ctl.step(h, sp)
        rows.append((res, h))
        h = np.array(integrate(h, res.flows_m3s, plant, 4.0))
    return rows


def test_the_switch_is_bumpless_in_the_estimate_and_the_flows():
    config = parse_config({"model": {"linearisation": "target"}})
    ctl = OffsetFreeMpc(config)
    rows = ramp(ctl, config.model.tanks())
    switches = [k for k, (res, _) in enumerate(rows) if res.relinearised]
    assert len(switches) >= 4  # a 25 mm ramp of h2 with the 5 mm threshold
    flows = np.array([res.flows_m3s for res, _ in rows])
    moves = np.abs(np.diff(flows, axis=0)).max(axis=1)
    for k in switches:
        # Step k is the first on the new model: its move is no larger than the ramp's own.
        assert moves[k - 1] <= 1.5 * max(moves[k - 4:k - 1].max(), moves[k + 1:k + 4].max())
        for res, h in rows[k - 1:k + 2]:  # the level estimate stays on the (noise-free) truth
            assert np.max(np.abs(res.estimate_m - h)) < 1e-5
        assert np.all(np.isfinite(rows[k][0].operating_flows_m3s))
        assert not np.allclose(rows[k][0].operating_flows_m3s, rows[k - 1][0].operating_flows_m3s)


def test_each_switch_lands_on_the_models_steady_state_at_the_target():
    """The new operating point is eq. (5) of the model at the target's h2 and h4: there eq. (1) is still."""
    config = parse_config({"model": {"linearisation": "target"}})
    ctl = OffsetFreeMpc(config)
    tanks = config.model.tanks()
    h = np.array(START)
    for k in range(100):
        res = ctl.step(h, (0.0935 + k * 1e-4, 0.0675 + k * 5e-5))
        if res.relinearised:
            break
        h = np.array(integrate(h, res.flows_m3s, tanks, 4.0))
    assert res.relinearised
    q0, h0 = ctl.model.operating_flows_m3s, ctl.model.operating_levels_m
    assert np.max(np.abs(level_derivatives(h0, q0, tanks))) < 1e-12
    # Within a threshold of the target of the step before, which the rebuild between the two cycles used.
    assert abs(h0[1] - res.target_levels_m[1]) < config.model.relinearise_threshold_m
    # And the model's A, B are eq. (9) there, discretised at the period (physics.py, ERRATA.md rows 2 and 4).
    A, B = discretise(*linearise(h0, tanks), config.controller.period_s)
    np.testing.assert_allclose(ctl.model.A, A, rtol=1e-11, atol=1e-13)
    np.testing.assert_allclose(ctl.model.B, B * 1e-3, rtol=1e-11)


def test_fixed_never_relinearises():
    config = parse_config({})
    rows = ramp(OffsetFreeMpc(config), config.model.tanks(), cycles=120)
    assert not any(res.relinearised for res, _ in rows)
    assert all(np.allclose(res.operating_flows_m3s, config.model.operating_flows_m3s) for res, _ in rows)


def test_a_reset_returns_to_the_configured_linearisation():
    config = parse_config({"model": {"linearisation": "target"}})
    ctl = OffsetFreeMpc(config)
    ramp(ctl, config.model.tanks(), cycles=120)
    assert not np.allclose(ctl.model.operating_flows_m3s, config.model.operating_flows_m3s)
    ctl.reset()
    np.testing.assert_allclose(ctl.model.operating_flows_m3s, config.model.operating_flows_m3s)


def test_the_linearised_model_matches_a_finite_difference_jacobian_of_eq_1():
    config = parse_config({})
    tanks = config.model.tanks()
    q0 = np.array([10.35e-6, 9.06e-6])
    m = linear_model_at(build_linear_model(config), tanks, config.limits, q0)
    h0 = m.operating_levels_m
    eps = 1e-7
    J = np.column_stack([(np.array(level_derivatives(h0 + eps * e, q0, tanks))
                          - np.array(level_derivatives(h0 - eps * e, q0, tanks))) / (2 * eps) for e in np.eye(4)])
    np.testing.assert_allclose(m.Ac, J, rtol=1e-5, atol=1e-9)
    np.testing.assert_allclose(m.x_max, (config.limits.level_max_m - h0) * 1e3)


@pytest.mark.parametrize("flows_ml_s", [(8.33, 7.5), (13.0, 12.0), (4.5, 5.0), (10.35, 9.06)])
def test_the_doubling_riccati_solution_is_scipys(flows_ml_s):
    config = parse_config({})
    m = linear_model_at(build_linear_model(config), config.model.tanks(), config.limits,
                        np.array(flows_ml_s) * 1e-6)
    w = weights_from_config(config)
    Aa, _, Ca = augmented(m)
    Qn, Rn = np.diag([0.04] * 4 + [0.01] * 4), np.eye(4)
    for args in ((m.A, m.B, w.Q, w.R), (Aa.T, Ca.T, Qn, Rn)):
        expected = solve_discrete_are(*args)
        np.testing.assert_allclose(solve_dare(*args), expected, rtol=1e-9, atol=1e-9 * np.abs(expected).max())


def test_the_doubling_refuses_an_unstabilisable_pair():
    with pytest.raises(np.linalg.LinAlgError):
        solve_dare(np.diag([1.5, 0.5]), np.array([[0.0], [1.0]]), np.eye(2), np.eye(1))


@pytest.mark.parametrize("key, value, why", [("linearisation", "nonlinear", "linearisation"),
                                             ("relinearise_threshold_m", 9.9e-5, "relinearise_threshold_m"),
                                             ("relinearise_threshold_m", 1.01, "relinearise_threshold_m")])
def test_bad_linearisation_keys_are_refused_by_name(key, value, why):
    with pytest.raises(ConfigError, match=why):
        parse_config({"model": {key: value}})


@pytest.mark.parametrize("threshold_m", [1e-4, 1.0])
def test_the_threshold_bounds_are_accepted(threshold_m):
    assert parse_config({"model": {"linearisation": "target", "relinearise_threshold_m": threshold_m}})


def test_check_refuses_a_bad_linearisation_in_one_line(tmp_path, capsys):
    from qtsd.cli.main import main

    path = tmp_path / "bad.toml"
    path.write_text('[model]\nlinearisation = "successive"\n')
    assert main(["check", str(path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "model.linearisation" in err[0] and "Traceback" not in err[0]


@pytest.mark.parametrize("flows_ml_s, period_s", [((8.33, 7.5), 4.0), ((13.8, 13.8), 4.0), ((4.2, 4.2), 60.0),
                                                  ((10.0, 5.0), 0.1), ((6.0, 12.0), 3600.0)])
def test_the_numpy_zero_order_hold_is_the_matrix_exponential(flows_ml_s, period_s):
    """zero_order_hold against physics.discretise (scipy's expm), over the periods the configuration allows."""
    from qtsd.control.model import zero_order_hold

    tanks = parse_config({}).model.tanks()
    Ac, Bc = linearise(steady_state_levels(np.array(flows_ml_s) * 1e-6, tanks), tanks)
    A, B = zero_order_hold(Ac, Bc, period_s)
    A_ref, B_ref = discretise(Ac, Bc, period_s)
    np.testing.assert_allclose(A, A_ref, rtol=1e-11, atol=1e-13)
    np.testing.assert_allclose(B, B_ref, rtol=1e-11, atol=1e-13 * np.abs(B_ref).max())


def test_a_replay_of_a_relinearising_run_reproduces_every_command(tmp_path):
    """qtsd replay runs the controller again on the log: the re-linearisations happen at the same cycles."""
    from qtsd.recording.reader import read_run
    from qtsd.tools.replay import replay

    config = parse_config({"model": {"linearisation": "target"}})
    scenario = parse_scenario({
        "duration_s": 600.0, "seed": 3, "plant": {"initial_levels_m": START, "sensor_noise_std_m": 0.0005},
        "setpoint": [{"at_s": 0.0, "h2_m": 0.0935, "h4_m": 0.0675}, {"at_s": 40.0, "h2_m": FAR[0], "h4_m": FAR[1]}]})
    run_scenario(scenario, config, log_path=tmp_path / "target.mcap")
    run = read_run(tmp_path / "target.mcap")
    assert sum(c["relinearised"] for c in run.cycles) >= 1
    k = next(k for k, c in enumerate(run.cycles) if c["relinearised"])
    assert run.cycles[k - 1]["operating_flows_m3s"] == pytest.approx(list(config.model.operating_flows_m3s))
    assert run.cycles[k]["operating_flows_m3s"] != pytest.approx(list(config.model.operating_flows_m3s))
    report = replay(run)
    assert report.compared == len(run.cycles) and report.differing_cycles == 0


def test_the_next_step_runs_on_the_new_model_and_a_return_to_a_known_point_is_not_rebuilt(monkeypatch):
    """The rebuild runs between two cycles; the operating points built before are kept."""
    import qtsd.control.controller as controller

    built = []
    monkeypatch.setattr(controller, "linear_model_at", lambda *a: built.append(a[-1]) or linear_model_at(*a))
    config = parse_config({"model": {"linearisation": "target"}})
    ctl = OffsetFreeMpc(config)
    tanks = config.model.tanks()
    h, switched = np.array(START), []
    for k in range(80):
        sp = FAR if 5 <= k < 40 else (0.0935, 0.0675)
        res = ctl.step(h, sp)
        if res.relinearised:
            switched.append(k)
        h = np.array(integrate(h, res.flows_m3s, tanks, 4.0))
    # The far step: the target moves at cycle 5, and cycle 6 runs on the model re-linearised there.
    assert switched == [6, 41]
    # Back to the configured operating point: known, so it is swapped in, not built again.
    assert len(built) == 1
    np.testing.assert_allclose(ctl.model.operating_flows_m3s, config.model.operating_flows_m3s, rtol=1e-9)


def test_a_pole_placement_observer_is_placed_again_at_each_operating_point():
    poles = [0.5, 0.55, 0.6, 0.65, 0.7, 0.75, 0.8, 0.85]
    config = parse_config({"model": {"linearisation": "target"}, "observer": {"design": "poles", "poles": poles}})
    ctl = OffsetFreeMpc(config)
    rows = ramp(ctl, config.model.tanks(), cycles=80)
    assert any(res.relinearised for res, _ in rows)
    assert not np.allclose(ctl.model.operating_flows_m3s, config.model.operating_flows_m3s)
    np.testing.assert_allclose(np.sort(ctl.observer_design.poles.real), poles, atol=1e-6)
    res, h = rows[-1]
    assert np.max(np.abs(res.estimate_m - h)) < 1e-5


def test_hostile_readings_and_setpoints_never_break_a_relinearising_controller():
    """NaN and inf readings, setpoints outside the tanks, the pumps' extremes: flows stay within the limits."""
    config = parse_config({"model": {"linearisation": "target", "relinearise_threshold_m": 1e-4}})
    lim = config.limits
    ctl = OffsetFreeMpc(config)
    rng = np.random.default_rng(7)
    nasty = [np.nan, np.inf, -np.inf, -1.0, 0.0, 0.19, 5.0]
    relinearised = 0
    for k in range(150):
        h = rng.uniform(0.0, 0.2, 4)
        if k % 3 == 0:
            h[rng.integers(4)] = rng.choice(nasty)
        sp = (rng.choice([0.02, 0.19, 0.1425, np.nan, 0.0]), rng.choice([0.02, 0.19, 0.100, np.inf, -0.1]))
        applied = None if k % 5 == 0 else tuple(rng.choice([0.0, lim.flow_min_m3s, lim.flow_max_m3s, 1e-5], 2))
        res = ctl.step(h, sp, applied)
        relinearised += res.relinearised
        assert np.all(np.isfinite(res.flows_m3s))
        assert np.all(res.flows_m3s >= lim.flow_min_m3s - 1e-15) and np.all(res.flows_m3s <= lim.flow_max_m3s + 1e-15)
    assert relinearised >= 3  # the rebuilds ran among it all


def test_a_failed_rebuild_keeps_the_model_in_use_says_so_and_is_not_retried_every_cycle(monkeypatch):
    """The Riccati doubling failing at the new point (a solver failure): the controller goes on, on its model."""
    import qtsd.control.controller as controller

    tries = []

    def failing(*args):
        tries.append(1)
        raise np.linalg.LinAlgError("the Riccati doubling did not converge (no stabilising solution?)")

    monkeypatch.setattr(controller, "solve_dare", failing)
    config = parse_config({"model": {"linearisation": "target"}})
    ctl = OffsetFreeMpc(config)
    tanks, lim = config.model.tanks(), config.limits
    h, notes = np.array(START), []
    for k in range(60):
        res = ctl.step(h, FAR if k >= 5 else (0.0935, 0.0675))
        assert not res.relinearised
        assert np.all(res.flows_m3s >= lim.flow_min_m3s) and np.all(res.flows_m3s <= lim.flow_max_m3s)
        notes.append(res.fallback)
        h = np.array(integrate(h, res.flows_m3s, tanks, 4.0))
    np.testing.assert_allclose(ctl.model.operating_flows_m3s, config.model.operating_flows_m3s)
    failed = [n for n in notes if n and "re-linearisation" in n]
    assert len(failed) == len(tries) == 1  # the target settles near the point that failed: not tried again
    assert "did not converge" in failed[0] and "the model stays linearised at [8.33, 7.5] ml/s" in failed[0]
    # and it still tracks the far setpoint on the fixed model
    assert np.max(np.abs(h[[1, 3]] - np.array(FAR))) < 2e-3
    # a target that moves away from where it failed is tried again
    for _ in range(10):
        res = ctl.step(h, (0.080, 0.060))
        h = np.array(integrate(h, res.flows_m3s, tanks, 4.0))
    assert len(tries) >= 2


def test_a_setpoint_that_asks_a_pump_for_no_flow_keeps_the_model_instead_of_stopping_the_run(tmp_path):
    """With limits.flow_min_m3s = 0 an h2 target at the bottom asks pump A for 0 ml/s, where eq. (9) has no
    linearisation (h1 = h2 = 0). Before, the ValueError went out of the runner and stopped the daemon."""
    from qtsd.recording.reader import read_run
    from qtsd.tools.replay import replay

    config = parse_config({"model": {"linearisation": "target"}, "limits": {"flow_min_m3s": 0.0, "level_min_m": 0.001}})
    scenario = parse_scenario({"duration_s": 200.0, "plant": {"initial_levels_m": START, "sensor_noise_std_m": 0.0},
                               "setpoint": [{"at_s": 0.0, "h2_m": 0.0935, "h4_m": 0.0675},
                                            {"at_s": 8.0, "h2_m": 0.002, "h4_m": 0.12}]})
    summary = run_scenario(scenario, config, log_path=tmp_path / "run.mcap")
    run = read_run(tmp_path / "run.mcap")
    notes = [c["fallback"] for c in run.cycles if c.get("fallback")]
    assert notes and all("re-linearisation at [0.0, " in n and "no linear model" in n for n in notes)
    assert all(c["operating_flows_m3s"] == pytest.approx([8.33e-6, 7.5e-6]) for c in run.cycles)
    assert summary.failed_solves == 0  # a note on a kept model is no failed QP
    flows = np.array([c["pump_flow_m3s"] for c in run.cycles])
    assert flows.min() >= 0.0 and flows.max() <= config.limits.flow_max_m3s
    report = replay(run)
    assert report.compared == len(run.cycles) and report.reproduced, report


def test_a_controller_resumed_from_the_record_whose_target_moved_switches_as_the_original_did():
    """qtsd replay of a log that begins mid-run: the state a record carries includes the owed check."""
    config = parse_config({"model": {"linearisation": "target"}})
    tanks = config.model.tanks()
    original = OffsetFreeMpc(config)
    h, inputs, records = np.array(START), [], []
    for k in range(30):
        sp = FAR if k >= 5 else (0.0935, 0.0675)
        res = original.step(h, sp)
        inputs.append((h, sp))
        records.append(res.record())
        h = np.array(integrate(h, res.flows_m3s, tanks, 4.0))
    k = next(k for k, r in enumerate(records) if r["relinearised"]) - 1  # the record whose target moved
    r = records[k]
    resumed = OffsetFreeMpc(config)
    resumed.resume_from(r["estimate_m"], r["disturbance_m"], r["controller_flows_m3s"], inputs[k][1],
                        operating_flows_m3s=r["operating_flows_m3s"], output_disturbance_m=r["output_disturbance_m"],
                        target_levels_m=r["target_levels_m"])
    for j in range(k + 1, 30):
        res = resumed.step(*inputs[j])
        assert res.relinearised == records[j]["relinearised"]
        np.testing.assert_allclose(res.flows_m3s, records[j]["controller_flows_m3s"], atol=1e-9)


def test_a_setpoint_that_needs_a_flow_just_above_its_lower_limit_is_clipped_a_while_and_then_held_exactly():
    """42.6/74.5 mm needs pump A at 4.18 ml/s, 0.03 ml/s above its 4.15 ml/s lower limit (eq. (5)). Re-linearised
    there, the target is clipped while the disturbance estimate settles (docs/model.md, "Successive
    linearisation"); it ends on the setpoint, unclipped."""
    from qtsd.plant.physics import flows_for_setpoint

    sp = (0.0426, 0.0745)
    config = parse_config({"model": {"linearisation": "target"}})
    tanks = config.model.tanks()
    flows, _ = flows_for_setpoint(*sp, tanks)
    assert 0 < flows[0] - config.limits.flow_min_m3s < 0.05e-6
    ctl = OffsetFreeMpc(config)
    h, clipped = np.array(START), []
    for _ in range(600):
        res = ctl.step(h, sp)
        clipped.append(res.target_clipped)
        h = np.array(integrate(h, res.flows_m3s, tanks, 4.0))
    assert any(clipped[:75]) and not any(clipped[300:])  # in the first 5 minutes, never after 20
    assert np.max(np.abs(h[[1, 3]] - np.array(sp))) < 1e-5
