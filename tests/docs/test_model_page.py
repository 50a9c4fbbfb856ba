"""The model page's numbers are the code's: the operating point it quotes (the paper's printed one is
wrong), the corrected rows 2 and 4 of eq. (9) against a finite-difference Jacobian of eq. (1), and the
Table II set-up it describes. The numbers are read from docs/model.md, so a page that drifts fails."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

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
