"""qtsd.control: observer, target (17), the MPC's QP and its fallbacks, the LQR comparison.

Plants are simulated here, independently of the controller: the discrete
linear model with an input disturbance (plant = model), or eq. (1) through
qtsd.plant.physics.integrate with Table II's mismatch (gamma 0.40/0.35 against the
model's 0.25/0.25). Expected values follow from the steady-state equations,
from a brute-force search, or from the pump limits of eq. (12).
"""

import numpy as np
import piqp
import pytest

from helpers.qp_states import constrained_states
from qtsd.config import Config
from qtsd.control import OffsetFreeMpc, SaturatedLqr, build_controller
from qtsd.plant.physics import integrate

CONFIG = Config()
LIM = CONFIG.limits
PERIOD = CONFIG.controller.period_s
PLANT = CONFIG.model.tanks().with_changes(gamma_a=0.40, gamma_b=0.35)  # Table II


@pytest.fixture
def ctl():
    return OffsetFreeMpc(CONFIG)


def assert_flows_ok(flows):
    flows = np.asarray(flows)
    assert flows.shape == (2,)
    assert np.all(np.isfinite(flows))
    assert np.all(flows >= LIM.flow_min_m3s) and np.all(flows <= LIM.flow_max_m3s), flows


def run_nonlinear(controller, plant, start, setpoint, duration_s):
    h = np.array(start, dtype=float)
    for _ in range(round(duration_s / PERIOD)):
        res = controller.step(h, setpoint)
        assert_flows_ok(res.flows_m3s)
        h = np.array(integrate(h, res.flows_m3s, plant, PERIOD))
    return h


# --- observer ---------------------------------------------------------------


def test_kalman_observer_is_stable(ctl):
    m, M = ctl.model, ctl.observer_design.M
    # Filter-form error map of the augmented model (13), built here from the model.
    Aa = np.block([[m.A, m.Bd], [np.zeros((4, 4)), np.eye(4)]])
    Ca = np.hstack([np.eye(4), np.zeros((4, 4))])
    poles = np.linalg.eigvals(Aa @ (np.eye(8) - M @ Ca))
    assert np.max(np.abs(poles)) < 1.0
    # What `qtsd check` reports is the same set.
    np.testing.assert_allclose(np.sort_complex(poles), np.sort_complex(ctl.observer_design.poles), atol=1e-9)


def test_disturbance_estimate_converges_on_the_linear_plant(ctl):
    m = ctl.model
    w = np.array([0.5, -0.3])  # ml/s lost or gained at each pump, unknown to the controller
    x = m.x_from_levels(m.operating_levels_m + np.array([0.005, 0.003, -0.004, -0.002]))
    setpoint = (0.100, 0.072)
    for _ in range(150):
        res = ctl.step(m.levels_from_x(x), setpoint)
        x = m.A @ x + m.B @ (m.u_from_flows(res.flows_m3s) + w)
    res = ctl.step(m.levels_from_x(x), setpoint)
    x_hat = m.x_from_levels(res.estimate_m)
    d_hat = res.disturbance_m * 1e3  # m per period -> mm per period
    # The estimate tracks the measurement and the disturbance is the plant's B w.
    np.testing.assert_allclose(x_hat, x, atol=1e-6)
    np.testing.assert_allclose(d_hat, m.B @ w, atol=1e-6)
    # Target (17): (A - I) x_bar + B u_bar + B_d d_hat = 0 and H x_bar = r.
    x_bar, u_bar = m.x_from_levels(res.target_levels_m), m.u_from_flows(res.target_flows_m3s)
    np.testing.assert_allclose((m.A - np.eye(4)) @ x_bar + m.B @ u_bar + m.Bd @ d_hat, 0.0, atol=1e-9)
    assert res.target_levels_m[[1, 3]] == pytest.approx(setpoint, abs=1e-12)
    assert not res.target_clipped
    # Offset-free: the plant's h2 and h4 sit at the setpoint.
    assert m.levels_from_x(x)[[1, 3]] == pytest.approx(setpoint, abs=1e-6)


# --- target (17) ------------------------------------------------------------


def steady_state_x(m, u, d=np.zeros(4)):
    return np.linalg.solve(np.eye(4) - m.A, m.B @ u + m.Bd @ d)


def test_reachable_target_is_the_exact_solution(ctl):
    m = ctl.model
    d = np.array([0.05, -0.02, 0.01, 0.03])
    r = m.r_from_setpoint((0.100, 0.072))
    t = ctl.targets.compute(d, r)
    assert not t.clipped
    np.testing.assert_allclose(t.x, steady_state_x(m, t.u, d), atol=1e-9)
    np.testing.assert_allclose(t.x[[1, 3]], r, atol=1e-9)


def test_unreachable_setpoint_gives_the_closest_admissible_target(ctl):
    m = ctl.model
    r = m.r_from_setpoint((0.18, 0.03))
    t = ctl.targets.compute(np.zeros(4), r)
    assert t.clipped
    assert_flows_ok(m.flows_from_u(t.u))
    np.testing.assert_allclose(t.x, steady_state_x(m, t.u), atol=1e-6)  # a steady state of the model
    levels = m.levels_from_x(t.x)
    assert np.all(levels >= LIM.level_min_m - 1e-6) and np.all(levels <= LIM.level_max_m + 1e-6)

    # Brute force: every flow pair on a grid over the pump limits whose steady state keeps the levels.
    w = 1.0 / np.array(CONFIG.controller.level_error_scale_m)[[1, 3]] ** 2
    u1, u2 = np.meshgrid(np.linspace(m.u_min[0], m.u_max[0], 241), np.linspace(m.u_min[1], m.u_max[1], 241))
    U = np.stack([u1.ravel(), u2.ravel()])
    X = np.linalg.solve(np.eye(4) - m.A, m.B) @ U
    ok = np.all((X >= m.x_min[:, None]) & (X <= m.x_max[:, None]), axis=0)
    assert ok.sum() > 100
    grid_best = np.min(w @ (X[[1, 3]][:, ok] - r[:, None]) ** 2)
    target_cost = w @ (t.x[[1, 3]] - r) ** 2
    assert target_cost <= grid_best * (1 + 1e-6) + 1e-9
    assert target_cost > 1.0  # and the setpoint really is out of reach (more than ~1 mm off)


# --- MPC: limits, QP status ---------------------------------------------------


def test_commands_stay_within_flow_limits_whatever_the_measurement(ctl):
    rng = np.random.default_rng(7)
    absurd = [[0.0] * 4, [0.25] * 4, [0.12, np.nan, 0.09, 0.07], [0.0, 0.25, 0.0, 0.25]]
    for k in range(60):
        levels = absurd[k % 4] if k % 3 == 0 else rng.uniform(0.0, 0.25, 4)
        setpoint = rng.uniform(0.02, 0.19, 2)
        assert_flows_ok(ctl.step(levels, setpoint).flows_m3s)


def test_qp_solves_in_normal_operation(ctl):
    rng = np.random.default_rng(3)
    h0 = ctl.model.operating_levels_m
    for _ in range(20):
        res = ctl.step(h0 + rng.normal(0.0, 0.003, 4), (0.100, 0.072))
        assert res.qp_status in ("PIQP_SOLVED", "UNCONSTRAINED", "ACTIVE_SET")
        assert res.fallback is None
        assert res.planned_flows_m3s.shape == (ctl.qp.Nc, 2)
        np.testing.assert_array_equal(res.flows_m3s, res.planned_flows_m3s[0])


def _piqp_reference(qp, problem):
    """The same QP solved by a PIQP solver of its own, set up from scratch on these vectors."""
    solver = piqp.DenseSolver()
    solver.settings.verbose = False
    solver.setup(np.asfortranarray(qp.Hq), problem.c, None, None, np.asfortranarray(qp.G),
                 problem.h_l, problem.h_u, problem.x_l, problem.x_u)
    assert solver.solve() == piqp.PIQP_SOLVED
    return solver.result.x


def test_unconstrained_shortcut_gives_the_qps_solution(ctl):
    # States from the operating point to near the level limits, setpoints inside and at the
    # edge of the feasible region: some cycles have no active limit, some a flow bound, some
    # a level limit. In each, the plan must be PIQP's solution of the same QP (within PIQP's
    # own accuracy; test_qp_fast_path holds every path to the exact solution within 1e-9 ml/s).
    qp = ctl.qp
    nv, nr = 2 * qp.Nc, qp.G.shape[0] // 2
    paths = {"UNCONSTRAINED": 0, "flow bound": 0, "level limit": 0}
    for dx0, x_t, u_t, u_prev in constrained_states(ctl.model, 150, seed=5):
        sol = qp.solve(dx0, x_t, u_t, u_prev)
        assert sol.solved
        problem = qp.problem()
        ref = _piqp_reference(qp, problem)
        # ml/s: the plan is the exact solution; PIQP at its default tolerances is within ~5e-5 of
        # it, and within 5.5e-3 when a level limit is active (1e4 per mm of slack; measured on
        # these states). 1e-2 ml/s is far below what a pump can resolve.
        np.testing.assert_allclose(sol.du, (qp.T @ ref[:nv]).reshape(qp.N, 2), rtol=0, atol=1e-2)
        if sol.status == "UNCONSTRAINED":
            paths["UNCONSTRAINED"] += 1
            v = sol.du[:qp.Nc].ravel()
            c = problem.c[:nv]
            # exact: the cost's gradient in the moves is zero, and PIQP finds no violated level limit
            assert np.abs(qp.Hq[:nv, :nv] @ v + c).max() < 1e-9 * np.abs(c).max()
            assert np.all(ref[nv:] < 1e-6)
        else:
            assert sol.status in ("PIQP_SOLVED", "ACTIVE_SET")
            x_l, x_u = problem.x_l[:nv], problem.x_u[:nv]
            on_bound = np.any(np.isclose(ref[:nv], x_l, atol=1e-6) | np.isclose(ref[:nv], x_u, atol=1e-6))
            rows = qp.G[:nr, :nv] @ ref[:nv]
            level_active = np.any(rows <= problem.h_l[:nr] + 1e-6) or np.any(rows >= problem.h_u[nr:] - 1e-6)
            assert on_bound or level_active  # the shortcut was left only because some limit is active
            paths["flow bound"] += on_bound
            paths["level limit"] += level_active
    assert all(n > 0 for n in paths.values()), paths


def test_first_step_does_not_kick(ctl):
    h0, q0 = ctl.model.operating_levels_m, ctl.model.operating_flows_m3s
    res = ctl.step(h0, h0[[1, 3]])
    assert res.flows_m3s == pytest.approx(q0, rel=0.01)


def test_nan_channel_gives_finite_flows(ctl):
    h0 = ctl.model.operating_levels_m
    for _ in range(5):
        res = ctl.step([h0[0], np.nan, h0[2], h0[3]], (0.100, 0.072))
        assert_flows_ok(res.flows_m3s)
        assert np.all(np.isfinite(res.estimate_m))


# --- closed loop with Table II's mismatch ---------------------------------------


def test_mpc_is_offset_free_on_the_mismatched_nonlinear_plant():
    setpoint = (0.0935, 0.0675)
    h = run_nonlinear(OffsetFreeMpc(CONFIG), PLANT, (0.06, 0.05, 0.05, 0.04), setpoint, 400.0)
    assert abs(h[1] - setpoint[0]) < 5e-4 and abs(h[3] - setpoint[1]) < 5e-4


def test_saturated_lqr_keeps_an_offset_on_the_same_plant():
    setpoint = (0.0935, 0.0675)
    h = run_nonlinear(SaturatedLqr(CONFIG), PLANT, (0.06, 0.05, 0.05, 0.04), setpoint, 400.0)
    assert max(abs(h[1] - setpoint[0]), abs(h[3] - setpoint[1])) > 1e-3


def test_build_controller_picks_the_kind():
    assert isinstance(build_controller(CONFIG), OffsetFreeMpc)
    assert isinstance(build_controller(CONFIG, "lqr"), SaturatedLqr)


# --- a failed solve never reaches the pumps ----------------------------------------


def test_failed_qp_continues_the_last_plan_then_holds_the_target(ctl):
    h = ctl.model.operating_levels_m + np.array([0.01, 0.005, -0.01, -0.005])
    setpoint = (0.100, 0.070)
    for _ in range(5):
        prev = ctl.step(h, setpoint)
    assert prev.fallback is None
    # PIQP gets one iteration, and no guessed active set may stand in for it
    ctl.qp.certify_guesses = False
    ctl.qp.max_iter = 1
    shifted = held = 0
    for _ in range(40):
        res = ctl.step(h, setpoint)
        assert res.qp_status != "PIQP_SOLVED"
        assert res.fallback
        assert_flows_ok(res.flows_m3s)
        if len(prev.planned_flows_m3s) >= 2:
            np.testing.assert_allclose(res.flows_m3s, prev.planned_flows_m3s[1], rtol=1e-12)
            shifted += 1
        else:
            np.testing.assert_allclose(res.flows_m3s, res.target_flows_m3s, rtol=1e-12)
            held += 1
        prev = res
    assert shifted > 0 and held > 0
    ctl.qp.max_iter = CONFIG.controller.solver_max_iter
    res = ctl.step(h, setpoint)
    assert res.qp_status == "PIQP_SOLVED" and res.fallback is None


# --- bugs -------------------------------------------------------------------------


# A NaN setpoint while a good plan exists is covered by the shifted-plan fallback;
# with no plan (first cycle, after reset(), or 29 cycles into a failure) the
# fallback is the target input, and the target of a NaN setpoint is NaN.


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_nan_setpoint_without_a_plan_gives_finite_flows(ctl):
    assert_flows_ok(ctl.step(ctl.model.operating_levels_m, (np.nan, 0.072)).flows_m3s)


@pytest.mark.filterwarnings("ignore::RuntimeWarning")
def test_controller_recovers_after_a_nan_setpoint(ctl):
    h0 = ctl.model.operating_levels_m
    ctl.step(h0, (np.nan, 0.072))
    for _ in range(3):
        assert_flows_ok(ctl.step(h0, (0.100, 0.072)).flows_m3s)


def test_nan_setpoint_holds_the_last_good_setpoint(ctl):
    h0 = ctl.model.operating_levels_m
    ctl.step(h0, (0.100, 0.072))
    res = ctl.step(h0, (np.nan, 0.072))
    assert "not finite" in res.fallback
    twin = OffsetFreeMpc(Config())  # the same history with the good setpoint throughout
    twin.step(h0, (0.100, 0.072))
    np.testing.assert_allclose(res.flows_m3s, twin.step(h0, (0.100, 0.072)).flows_m3s, rtol=1e-9)


@pytest.mark.parametrize("kind", ["mpc", "lqr"])
def test_nan_setpoint_before_any_good_one_holds_the_operating_point(kind):
    ctl, twin = build_controller(CONFIG, kind), build_controller(CONFIG, kind)
    h0 = ctl.model.operating_levels_m
    res = ctl.step(h0, (np.nan, 0.072))
    assert_flows_ok(res.flows_m3s)
    assert "not finite" in res.fallback
    # Held: the setpoint of the operating point (h2, h4 of h0), as if it had been asked for.
    np.testing.assert_allclose(res.target_levels_m[[1, 3]], h0[[1, 3]], rtol=1e-9)
    np.testing.assert_allclose(res.flows_m3s, twin.step(h0, h0[[1, 3]]).flows_m3s, rtol=1e-9)


def test_lqr_holds_the_last_good_setpoint():
    lqr = SaturatedLqr(CONFIG)
    h = lqr.model.operating_levels_m + np.array([0.004, 0.002, -0.003, -0.001])
    good = lqr.step(h, (0.100, 0.072))
    assert good.fallback is None
    for bad in [(0.100, np.inf), (np.nan, np.nan)]:
        res = lqr.step(h, bad)
        assert_flows_ok(res.flows_m3s)  # it used to return NaN flows
        assert "not finite" in res.fallback
        np.testing.assert_allclose(res.target_levels_m[[1, 3]], (0.100, 0.072), rtol=1e-9)
        np.testing.assert_allclose(res.flows_m3s, good.flows_m3s, rtol=1e-12)


@pytest.mark.parametrize("kind", ["mpc", "lqr"])
def test_same_inputs_give_bit_identical_flows(kind):
    # Replay of a log depends on it: two controllers, and one after reset(), fed the same
    # measurements (noisy, with a failed channel and a setpoint move) ask for the same flows.
    rng = np.random.default_rng(11)
    h0 = SaturatedLqr(CONFIG).model.operating_levels_m  # near it, neither controller saturates
    levels = [h0 + rng.normal(0.0, 5e-4, 4) for _ in range(60)]
    levels[20][2] = np.nan
    setpoints = [(h0[1], h0[3])] * 30 + [(h0[1] + 0.001, h0[3] - 0.001)] * 30

    def run(ctl):
        return np.array([ctl.step(y, sp).flows_m3s for y, sp in zip(levels, setpoints)])

    first, second = build_controller(CONFIG, kind), build_controller(CONFIG, kind)
    a = run(first)
    np.testing.assert_array_equal(a, run(second))
    first.reset()
    np.testing.assert_array_equal(a, run(first))
    assert np.ptp(a[:, 0]) > 1e-8 and np.ptp(a[:, 1]) > 1e-8  # the flows really moved (> 0.01 ml/s)
