"""The model page's numbers are the code's: the operating point it quotes (the paper's printed one is
wrong), the corrected rows 2 and 4 of eq. (9) against a finite-difference Jacobian of eq. (1), and the
Table II set-up it describes. The numbers are read from docs/model.md, so a page that drifts fails."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

from helpers.qp_states import constrained_states
from qtsd.config import Config
from qtsd.plant.physics import level_derivatives, linearise, steady_state_levels
from qtsd.scenario import load_scenario

ROOT = Path(__file__).resolve().parents[2]
PAGE = (ROOT / "docs" / "model.md").read_text()


def test_the_operating_point_the_page_quotes_is_eq_5_at_the_default_flows():
    quoted = re.search(r"eq\. \(5\) gives\s+h = \(([\d., ]+)\) m", PAGE).group(1)
    config = Config()
    levels = steady_state_levels(config.model.operating_flows_m3s, config.model.tanks())
    assert np.allclose([float(v) for v in quoted.split(",")], levels, atol=5e-5)
    printed = (0.166, 0.115, 0.099, 0.058)  # the paper's (10), which the page calls wrong
    assert "(0.166, 0.115, 0.099, 0.058)" in PAGE and not np.allclose(printed, levels, atol=1e-3)


def test_the_page_s_linear_model_is_the_jacobian_of_eq_1():
    config = Config()
    p = config.model.tanks()
    flows = np.array(config.model.operating_flows_m3s)
    h0 = steady_state_levels(flows, p)
    A, B = linearise(h0, p)[:2]
    A1, A2, A3, A4 = p.tank_areas_m2
    a1, a2, a3, a4 = p.outlet_areas_m2
    g = config.model.gravity_m_s2
    tau = [A1 / a1 * np.sqrt(2 * (h0[0] - h0[1]) / g), A2 / a2 * np.sqrt(2 * h0[1] / g),
           A3 / a3 * np.sqrt(2 * (h0[2] - h0[3]) / g), A4 / a4 * np.sqrt(2 * h0[3] / g)]
    page_A = np.array([  # the page's A_c, row by row
        [-1 / tau[0], 1 / tau[0], 0, 0],
        [A1 / (A2 * tau[0]), -1 / tau[1] - A1 / (A2 * tau[0]), 0, 0],
        [0, 0, -1 / tau[2], 1 / tau[2]],
        [0, 0, A3 / (A4 * tau[2]), -1 / tau[3] - A3 / (A4 * tau[2])],
    ])
    step = 1e-7
    jacobian = np.column_stack([
        (np.array(level_derivatives(h0 + step * e, flows, p)) - np.array(level_derivatives(h0 - step * e, flows, p)))
        / (2 * step) for e in np.eye(4)])
    assert np.allclose(page_A, jacobian, rtol=1e-4) and np.allclose(A, page_A, rtol=1e-6)
    assert "A1/(A2 τ1)       −1/τ2 − A1/(A2 τ1)" in PAGE


def test_table_ii_is_the_set_up_the_page_describes():
    scenario = load_scenario(ROOT / "config" / "scenarios" / "paper-table2.toml")
    assert (scenario.plant.gamma_a, scenario.plant.gamma_b) == (0.40, 0.35)
    assert (Config().model.gamma_a, Config().model.gamma_b) == (0.25, 0.25)
    assert [s.at_s for s in scenario.setpoint] == [0.0, 500.0]
    assert "γa = 0.40, γb = 0.35 against the model's\n0.25/0.25, and the setpoint changes at 500 s" in PAGE


def _said(pattern: str) -> tuple[float, ...]:
    found = re.search(pattern, re.sub(r"\s+", " ", PAGE))
    assert found, pattern
    return tuple(float(g) for g in found.groups())


def test_the_wall_flow_is_a_straight_line_through_zero_below_a_tenth_of_a_millimetre():
    """"the flow through a wall reverses when h2 > h1, so the simulator uses s(Δ), with a straight line through zero
    for |Δ| < 0.1 mm": T1's outflow to T2 (pumps off, so dh1/dt = −a1/A1 · s(h1 − h2)) is proportional to Δ inside
    the band, reverses with it, and is the orifice's √(2g|Δ|) outside."""
    (band_mm,) = _said(r"with a straight line through zero for \|Δ\| < ([\d.]+) mm")
    p = Config().model.tanks()
    a1, A1, g = p.outlet_areas_m2[0], p.tank_areas_m2[0], p.gravity_m_s2

    def dh1(delta_m):
        return level_derivatives([0.1 + delta_m, 0.1, 0.1, 0.1], [0.0, 0.0], p)[0]

    inside = [band_mm * 1e-3 * f for f in (0.1, 0.3, 0.6, 0.9)]
    slopes = [dh1(d) / d for d in inside]
    assert np.allclose(slopes, slopes[0], rtol=1e-9) and slopes[0] < 0  # a line through zero
    assert dh1(-inside[1]) == pytest.approx(-dh1(inside[1]), rel=1e-12)  # reversed with Δ
    for d in (band_mm * 1e-3, 2e-3, 0.05):
        assert dh1(d) == pytest.approx(-a1 / A1 * np.sqrt(2 * g * d), rel=1e-12)


def test_table_ii_s_cycles_are_unconstrained_but_for_the_page_s_count(tmp_path):
    """"At a setpoint every cycle is unconstrained; in the Table II run 322 of 375 are.": the dry run of
    config/scenarios/paper-table2.toml, its log's `qp_status`, and no PIQP call in it."""
    from qtsd.recording.reader import read_run
    from qtsd.sim.dry_run import run_scenario

    unconstrained, total = _said(r"in the Table II run (\d+) of (\d+) are")
    log = tmp_path / "table2.mcap"
    run_scenario(load_scenario(ROOT / "config" / "scenarios" / "paper-table2.toml"), Config(), log_path=log)
    statuses = [c["qp_status"] for c in read_run(log).cycles]
    assert len(statuses) == total and statuses.count("UNCONSTRAINED") == unconstrained
    assert set(statuses) <= {"UNCONSTRAINED", "ACTIVE_SET"}


def test_the_lqr_s_demand_on_table_ii_is_the_page_s(tmp_path):
    """"On the Table II scenario it demands up to 43.1 ml/s against the 13.85 ml/s limit, in 21 of 375 cycles":
    its recorded `demand_flows_m3s`, the flows before the clamp, against the configuration's flow limits (12)."""
    from qtsd.recording.reader import read_run
    from qtsd.sim.dry_run import run_scenario

    peak_mls, limit_mls, cycles_over, total = _said(
        r"it demands up to ([\d.]+) ml/s against the ([\d.]+) ml/s limit, in (\d+) of (\d+) cycles")
    log = tmp_path / "lqr.mcap"
    run_scenario(load_scenario(ROOT / "config" / "scenarios" / "paper-table2.toml"), Config(), "lqr", log_path=log)
    cycles = read_run(log).cycles
    demand = np.array([c["demand_flows_m3s"] for c in cycles])
    limits = Config().limits
    outside = (demand > limits.flow_max_m3s) | (demand < limits.flow_min_m3s)
    assert limits.flow_max_m3s * 1e6 == pytest.approx(limit_mls)
    assert round(np.nanmax(demand) * 1e6, 1) == peak_mls
    assert int(outside.any(axis=1).sum()) == cycles_over and len(cycles) == total
    pumped = np.array([c["pump_flow_m3s"] for c in cycles])
    assert np.nanmax(pumped) <= limits.flow_max_m3s  # the pumps get the clamped flows


@pytest.mark.slow
def test_the_far_step_s_figures_are_the_page_s():
    """"On the perfect-model plant, the step from the operating point to 142.5/100 mm (h1 settles at 185 mm, 5 mm
    under its limit) in a dry run, noise-free: `fixed` lets h1 reach 190.3 mm (0.28 mm over the limit), overshoots
    h2 by 0.6 mm and undershoots h4 by 0.4 mm, and is still 0.23 mm off 200 s after the step; `target` keeps h1 to
    188.7 mm, 1.3 mm under the limit, and is within 0.03 mm from then on. The IAE (h2 + h4) is 3724.5 against
    3738.3 mm·s: h4 1273 against 1292, h2 2451 against 2447" - the run `qtsd bench --relinearise` makes
    (qtsd.tools.bench.controller)."""
    from qtsd.config import parse_config
    from qtsd.scenario import parse_scenario
    from qtsd.sim.dry_run import run_scenario

    settle, h1_fixed, over_fixed, h2_over, h4_under, off_fixed, h1_target, under_target, off_target = _said(
        r"h1 settles at ([\d.]+) mm, 5 mm under its limit\) in a dry run, noise-free: `fixed` lets h1 reach ([\d.]+) mm "
        r"\(([\d.]+) mm over the limit\), overshoots h2 by ([\d.]+) mm and undershoots h4 by ([\d.]+) mm, and is still "
        r"([\d.]+) mm off 200 s after the step; `target` keeps h1 to ([\d.]+) mm, ([\d.]+) mm under the limit, "
        r"and is within ([\d.]+) mm")
    iae_target, iae_fixed, h4_target, h4_fixed, h2_target, h2_fixed = _said(
        r"The IAE \(h2 \+ h4\) is ([\d.]+) against ([\d.]+) mm·s: h4 (\d+) against (\d+), h2 (\d+) against (\d+)")
    config = Config()
    start = [float(h) for h in steady_state_levels(config.model.operating_flows_m3s, config.model.tanks())]
    far = (0.1425, 0.100)
    limit_mm = config.limits.level_max_m * 1e3
    runs = {}
    for lin in ("fixed", "target"):
        scenario = parse_scenario({
            "duration_s": 1500.0, "plant": {"gamma_a": config.model.gamma_a, "gamma_b": config.model.gamma_b,
                                            "initial_levels_m": start, "sensor_noise_std_m": 0.0},
            "setpoint": [{"at_s": 0.0, "h2_m": start[1], "h4_m": start[3]},
                         {"at_s": 100.0, "h2_m": far[0], "h4_m": far[1]}]})
        runs[lin] = run_scenario(scenario, parse_config({"model": {"linearisation": lin}}))
    for _lin, s in runs.items():
        t, h = s.times_s, s.true_levels_m * 1e3
        assert round(h[-1, 0]) == settle and round(limit_mm - h[-1, 0]) == 5
    fixed, target = runs["fixed"], runs["target"]
    t, h = fixed.times_s, fixed.true_levels_m * 1e3
    after, late = t >= 100.0, t >= 300.0
    reached_h4 = np.flatnonzero(after & (h[:, 3] >= far[1] * 1e3))[0]
    assert round(h[after, 0].max(), 1) == h1_fixed and round(fixed.worst_level_violation_m * 1e3, 2) == over_fixed
    assert round((h[after, 1] - far[0] * 1e3).max(), 1) == h2_over
    assert round((far[1] * 1e3 - h[reached_h4:, 3]).max(), 1) == h4_under
    assert round(np.abs(h[late][:, [1, 3]] - np.array(far) * 1e3).max(), 2) == off_fixed
    t, h = target.times_s, target.true_levels_m * 1e3
    assert round(h[t >= 100.0, 0].max(), 1) == h1_target and target.worst_level_violation_m == 0.0
    assert round(limit_mm - h[t >= 100.0, 0].max(), 1) == under_target
    assert np.abs(h[t >= 300.0][:, [1, 3]] - np.array(far) * 1e3).max() <= off_target
    iae = {lin: (s.segments[1].iae_h2_m_s * 1e3, s.segments[1].iae_h4_m_s * 1e3) for lin, s in runs.items()}
    assert (round(sum(iae["target"]), 1), round(sum(iae["fixed"]), 1)) == (iae_target, iae_fixed)
    assert (round(iae["target"][1]), round(iae["fixed"][1])) == (h4_target, h4_fixed)
    assert (round(iae["target"][0]), round(iae["fixed"][0])) == (h2_target, h2_fixed)


def test_the_qp_has_the_page_s_free_moves_horizon_and_checked_steps():
    """"There are 8 free moves over the 30-step horizon. The level limits are checked at every step while the moves
    are free, and at every second step after that.": the default configuration's QP, whose level rows are 4 tanks x
    2 sides at each checked prediction step (1-based: step k is x(k))."""
    from qtsd.control import OffsetFreeMpc

    free, horizon = (int(v) for v in _said(r"There are (\d+) free moves over the (\d+)-step horizon"))
    config = Config()
    assert (config.controller.control_horizon, config.controller.horizon) == (free, horizon)
    qp = OffsetFreeMpc(config).qp
    assert (qp.Nc, qp.N) == (free, horizon)
    steps = qp.checked_steps
    assert steps[:free] == list(range(1, free + 1))  # every step while the moves are free
    after = steps[free - 1:]  # from the last free step on
    assert all(b - a == 2 for a, b in zip(after, after[1:])) and after[-1] == horizon  # then every second, to N
    assert qp.G.shape[0] == 2 * 4 * len(steps)


def _steady_state_at(h2_m: float, h4_m: float, config: Config) -> np.ndarray:
    """All four levels of eq. (5) at the setpoint (h2, h4): where a plant sits that holds it."""
    from qtsd.plant.physics import flows_for_setpoint

    return np.asarray(flows_for_setpoint(h2_m, h4_m, config.model.tanks())[1], dtype=float)


def test_a_relinearising_run_keeps_the_page_s_operating_points_and_swaps_them_in_within_a_fifth():
    """"The last 16 operating points are kept: a target that returns to within a fifth of the threshold of one of
    them swaps that design in": with `model.linearisation = "target"`, a run that visits 17 setpoints more than the
    threshold apart builds 17 models; returning to the last 16 builds none (each return runs on the design built
    there), the first is gone and is built again; a target half a fifth of the threshold from a kept point takes
    that point's design, one at 1.5 fifths gets its own. Builds are counted at the linearisation
    (controller.linear_model_at), the real one underneath."""
    import qtsd.control.controller as controller
    from qtsd.config import parse_config
    from qtsd.control import OffsetFreeMpc
    from qtsd.control.model import linear_model_at

    (kept,) = (int(v) for v in _said(r"The last (\d+) operating points are kept"))
    fraction = {"a fifth": 0.2, "a quarter": 0.25, "a tenth": 0.1, "half": 0.5}[
        re.search(r"returns to within (a fifth|a quarter|a tenth|half) of the threshold", re.sub(r"\s+", " ", PAGE))[1]]
    config = parse_config({"model": {"linearisation": "target"}})
    threshold_m, limits = config.model.relinearise_threshold_m, config.limits
    built = []
    mp = pytest.MonkeyPatch()
    mp.setattr(controller, "linear_model_at", lambda *a: built.append(a[-1]) or linear_model_at(*a))
    ctl = OffsetFreeMpc(config)

    def visit(setpoint):
        """From a controller reset (the configured model, a fresh estimate), one cycle at ``setpoint`` measuring its
        steady state, then the work between cycles: the operating point the next cycle runs on. The reset makes
        the cycle's target the setpoint itself (the estimate has no transient to clip it) and leaves the kept
        designs alone."""
        ctl.reset()
        ctl.step(_steady_state_at(*setpoint, config), setpoint)
        ctl.between_cycles()
        return ctl.model.operating_levels_m.copy()

    home = ctl.model.operating_levels_m.copy()
    points, levels = [], [home]
    for h2 in (0.080, 0.090, 0.100, 0.110, 0.120):
        for h4 in (0.050, 0.060, 0.070, 0.080):
            h = _steady_state_at(h2, h4, config)
            far = all(np.max(np.abs(h - other)) > 1.5 * threshold_m for other in levels)
            if far and h.max() < limits.level_max_m - 0.01:
                points.append((h2, h4))
                levels.append(h)
    points = points[:kept + 1]
    assert len(points) == kept + 1
    try:
        first_visit = [visit(p) for p in points]
        assert len(built) == kept + 1  # each new point is built
        assert ctl.kept_operating_points == kept
        for p, was in zip(points, first_visit):
            assert np.allclose(was, _steady_state_at(*p, config), atol=1e-9)  # linearised where the target is
        for p, was in reversed(list(zip(points[1:], first_visit[1:]))):  # the last `kept`, newest first
            assert np.array_equal(visit(p), was)  # that point's own design, not a new one
        assert len(built) == kept + 1
        visit(points[0])  # the oldest one went when the 17th came
        assert len(built) == kept + 2
        # near a kept point (points[5]), from the configured point (more than the threshold away)
        base_levels = _steady_state_at(*points[5], config)
        def offset(dh2):
            return np.max(np.abs(_steady_state_at(points[5][0] + dh2, points[5][1], config) - base_levels))
        per_m = offset(1e-4) / 1e-4  # how far the levels' steady state moves per metre of h2
        inside, outside = 0.5 * fraction * threshold_m / per_m, 1.5 * fraction * threshold_m / per_m
        assert offset(inside) < fraction * threshold_m < offset(outside) < threshold_m
        assert np.array_equal(visit((points[5][0] + inside, points[5][1])), first_visit[5])
        assert len(built) == kept + 2  # swapped in
        moved = visit((points[5][0] + outside, points[5][1]))
        assert len(built) == kept + 3 and not np.array_equal(moved, first_visit[5])  # built where it was asked
    finally:
        mp.undo()


def test_piqp_at_its_defaults_is_within_the_page_s_distance_of_the_exact_plan():
    """"PIQP at its defaults is within 5e-5 ml/s of it with no level limit active, 5.5e-3 ml/s with one": each
    plan (the QP's exact solution) against a PIQP DenseSolver set up from scratch on the same QP with its default
    settings, on the states of the PIQP comparison in tests/control/test_controller.py. The figures must be the
    worst case seen, and not more than twice it (a figure that far above the error would promise nothing)."""
    import piqp

    from qtsd.control import OffsetFreeMpc

    free, active = _said(r"PIQP at its defaults is within ([\d.e-]+) ml/s of it with no level limit active, "
                         r"([\d.e-]+) ml/s with one")
    qp = OffsetFreeMpc(Config()).qp
    nv, nr = 2 * qp.Nc, qp.G.shape[0] // 2
    worst = {False: 0.0, True: 0.0}
    for dx0, x_t, u_t, u_prev in constrained_states(qp.model, 150, seed=5):
        plan = qp.solve(dx0, x_t, u_t, u_prev)
        problem = qp.problem()
        solver = piqp.DenseSolver()
        solver.settings.verbose = False
        solver.setup(np.asfortranarray(qp.Hq), problem.c, None, None, np.asfortranarray(qp.G),
                     problem.h_l, problem.h_u, problem.x_l, problem.x_u)
        assert solver.solve() == piqp.PIQP_SOLVED
        piqp_du = (qp.T @ solver.result.x[:nv]).reshape(qp.N, 2)
        moves = np.linalg.lstsq(qp.T, plan.du.ravel(), rcond=None)[0]  # the plan's free moves
        rows = qp.G[:nr, :nv] @ moves
        level_active = bool(np.any(rows <= problem.h_l[:nr] + 1e-6) or np.any(rows >= problem.h_u[nr:] - 1e-6))
        worst[level_active] = max(worst[level_active], float(np.abs(plan.du - piqp_du).max()))
    assert free / 2 < worst[False] <= free, worst
    assert active / 2 < worst[True] <= active, worst


# -- Propositions 1 and 2 (the paper's, on the augmented model (13) and the observer (14)) ---------------
MIXED = {"disturbance_model": "mixed",  # state disturbances on T1 and T3, output disturbances on h2 and h4
         "disturbance_matrix": [[1, 0, 0, 0], [0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 0, 0]],
         "output_disturbance_matrix": [[0, 0, 0, 0], [0, 0, 1, 0], [0, 0, 0, 0], [0, 0, 0, 1]]}


def _observer_config(disturbances: str, design: str) -> Config:
    from qtsd.config import parse_config

    observer = dict(MIXED) if disturbances == "mixed" else {"disturbance_model": disturbances}
    if design == "poles":
        n = 4 + (2 if disturbances == "input" else 4)
        observer |= {"design": "poles", "poles": [0.5 + 0.04 * i for i in range(n)]}
    return parse_config({"observer": observer})


@pytest.mark.parametrize("design", ["kalman", "poles"])
@pytest.mark.parametrize("disturbances", ["state", "input", "output", "mixed"])
def test_proposition_2_every_stable_observer_qtsd_designs_has_l_d_of_full_row_rank(disturbances, design):
    """"Proposition 2 (a stable observer has L_d of full row rank)": on each disturbance model and design, the
    observer is stable and L_d = (A_a M)'s disturbance rows is far from rank-deficient (its singular values)."""
    from qtsd.control.model import build_linear_model
    from qtsd.control.observer import design_observer

    config = _observer_config(disturbances, design)
    model = build_linear_model(config)
    observer = design_observer(model, config.observer)
    assert np.max(np.abs(observer.poles)) < 1
    l_d = (observer.Aa @ observer.M)[4:, :]
    singular = np.linalg.svd(l_d, compute_uv=False)
    assert l_d.shape[0] == model.n_disturbances and singular.min() > 1e-6 * singular.max()


@pytest.mark.parametrize("uncorrected", [[4, 5, 6, 7], [7]], ids=["l_d-zero", "l_d-rank-3"])
def test_an_observer_whose_l_d_is_rank_deficient_is_refused_as_unstable(uncorrected):
    """The other side of Proposition 2, which the page states as what qtsd checks: an L_d without full row rank
    leaves a direction of d uncorrected, a pole at 1, and the design is refused. The Kalman design's Riccati
    solution with the rows and columns of some disturbances zeroed gives such an L_d (those rows of M zero)."""
    from scipy.linalg import solve_discrete_are

    from qtsd.control.model import build_linear_model
    from qtsd.control.observer import augmented, design_observer, kalman_noise
    from qtsd.errors import DesignError

    config = Config()
    model = build_linear_model(config)
    Aa, _, Ca = augmented(model)
    P = solve_discrete_are(Aa.T, Ca.T, *kalman_noise(config.observer, model))
    P[uncorrected, :] = 0.0
    P[:, uncorrected] = 0.0
    M = P @ Ca.T @ np.linalg.inv(Ca @ P @ Ca.T + kalman_noise(config.observer, model)[1])
    assert np.linalg.matrix_rank((Aa @ M)[4:, :]) == 4 - len(uncorrected)  # the L_d this design has
    with pytest.raises(DesignError, match=r"observer: unstable, largest pole modulus 1\.000000 >= 1"):
        design_observer(model, config.observer, riccati_P=P)
    assert "an observer whose L_d has not full row rank leaves a disturbance uncorrected" in re.sub(r"\s+", " ", PAGE)
