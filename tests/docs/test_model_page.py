"""The model page's numbers are the code's: the operating point it quotes (the paper's printed one is
wrong), the corrected rows 2 and 4 of eq. (9) against a finite-difference Jacobian of eq. (1), and the
Table II set-up it describes. The numbers are read from docs/model.md, so a page that drifts fails."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
import pytest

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
    for lin, s in runs.items():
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
