"""`qtsd check`'s closed-loop analysis (issue 12): poles, steady-state gain, the conditions per disturbance model.

The poles are not checked against the code's own matrix but against the
real controller (observer, target, QP): its steps on its own linear model
identify the closed loop's matrix by least squares. Before issue 12
`qtsd check` printed the terminal LQR's poles under the MPC's name; their
largest modulus is not the loop's.
"""

from __future__ import annotations

import re

import numpy as np
import pytest

from qtsd.cli.main import main
from qtsd.config import parse_config
from qtsd.control import build_controller
from qtsd.plant.physics import steady_state_levels


def check_output(capsys, tmp_path, text: str) -> str:
    path = tmp_path / "c.toml"
    path.write_text(text)
    assert main(["check", str(path)]) == 0
    return capsys.readouterr().out


def largest_modulus_after(out: str, heading: str) -> float:
    """The 'largest modulus' line that follows ``heading`` in the output."""
    tail = out[out.index(heading):]
    return float(re.search(r"largest modulus ([0-9.]+)", tail).group(1))


def printed_poles(out: str, heading: str) -> np.ndarray:
    line = out[out.index(heading):].splitlines()[1]
    return np.array([complex(v.strip()) for v in line.split(",")])


def identified_closed_loop(model_name: str) -> tuple[np.ndarray, float]:
    """The closed-loop matrix of the real controller, identified from its steps; and the terminal LQR's radius.

    State s = [x; z; u_prev]: the plant (its own linear model), the observer's estimate and the flow
    applied last. From each of 40 random states one real step (observer, target, QP) gives the next; the
    map s -> s' is linear while no limit is active, and least squares recovers it.
    """
    ctl = build_controller(parse_config({"observer": {"disturbance_model": model_name}}), "mpc")
    m = ctl.model
    setpoint = m.operating_levels_m[[1, 3]]  # r = 0 in the model's coordinates
    rng = np.random.default_rng(12)
    nz = ctl.observer_design.Aa.shape[0]
    before, after = [], []
    for _ in range(40):
        x, z, u = rng.normal(0, 0.5, 4), rng.normal(0, 0.05, nz), rng.normal(0, 0.2, 2)
        ctl.observer.z = z.copy()
        x_next = m.A @ x + m.B @ u
        res = ctl.step(m.levels_from_x(x_next), setpoint, m.flows_from_u(u))
        assert res.qp_status == "UNCONSTRAINED"  # the analysis is of the unconstrained loop
        before.append(np.concatenate([x, z, u]))
        after.append(np.concatenate([x_next, ctl.observer.z, m.u_from_flows(res.flows_m3s)]))
    S0, S1 = np.array(before).T, np.array(after).T
    phi = S1 @ np.linalg.pinv(S0)
    np.testing.assert_allclose(phi @ S0, S1, atol=1e-9)  # linear indeed
    P = ctl.qp.terminal_P
    K = np.linalg.solve(ctl.weights.R + m.B.T @ P @ m.B, m.B.T @ P @ m.A)
    return np.linalg.eigvals(phi), float(np.max(np.abs(np.linalg.eigvals(m.A - m.B @ K))))


@pytest.mark.parametrize("model_name", ["state", "input", "output"])
def test_the_closed_loop_poles_are_those_of_the_real_controllers_loop(capsys, tmp_path, model_name):
    out = check_output(capsys, tmp_path, f'[observer]\ndisturbance_model = "{model_name}"\n')
    heading = "poles of the unconstrained closed loop (plant, observer and MPC, with the previous input as a state"
    printed = printed_poles(out, heading)
    identified, terminal_lqr = identified_closed_loop(model_name)
    assert len(printed) == len(identified) == 4 + 4 + (2 if model_name == "input" else 4) + 2
    for pole in identified:  # each to the 4 decimals printed
        assert np.min(np.abs(printed - pole)) < 1e-4, (pole, printed)
    radius = float(np.max(np.abs(identified)))
    assert largest_modulus_after(out, heading) == pytest.approx(radius, abs=1e-4)
    # What was printed as the MPC's before: the terminal LQR alone, whose radius is not this loop's.
    assert abs(terminal_lqr - radius) > 1e-3


def _gain_sign(out: str) -> str:
    return re.search(r"det G = \S+ s\^2/m\^4: sign ([+-])", out).group(1)


@pytest.mark.parametrize("gammas", [(0.25, 0.25), (0.6, 0.6)])
def test_the_steady_state_gain_and_its_sign_are_those_of_eq_5(capsys, tmp_path, gammas):
    """The sign is that of det d(h2, h4)/d(q_a, q_b) of the nonlinear steady state (5), by finite differences."""
    ga, gb = gammas
    # At gamma 0.6/0.6 the default operating flows leave the level limits: a point inside them.
    flows = "" if ga + gb < 1 else "operating_flows_m3s = [9e-6, 9e-6]\n"
    out = check_output(capsys, tmp_path, f"[model]\ngamma_a = {ga}\ngamma_b = {gb}\n{flows}")
    config = parse_config({"model": {"gamma_a": ga, "gamma_b": gb} | (
        {} if ga + gb < 1 else {"operating_flows_m3s": [9e-6, 9e-6]})})
    tanks, q0, dq = config.model.tanks(), np.array(config.model.operating_flows_m3s), 1e-9
    jac = np.column_stack([(steady_state_levels(q0 + dq * e, tanks) - steady_state_levels(q0 - dq * e, tanks))
                           [[1, 3]] / (2 * dq) for e in np.eye(2)])
    assert _gain_sign(out) == ("+" if np.linalg.det(jac) > 0 else "-")
    assert _gain_sign(out) == ("+" if ga + gb < 1 else "-")  # 1 - gamma_a - gamma_b, the paper's eq. (5)
    printed = [float(v) for v in re.search(r"G =\n\s+\[\s*(\S+)\s+(\S+) \]\n\s+\[\s*(\S+)\s+(\S+) \]", out).groups()]
    np.testing.assert_allclose(np.array(printed).reshape(2, 2), jac * 1e3 / 1e6, rtol=1e-3)


def test_the_conditions_are_shown_per_disturbance_model(capsys, tmp_path):
    out = check_output(capsys, tmp_path, "")
    block = out[out.index("offset-free conditions per disturbance model"):out.index("feasible setpoints")]
    assert "state (configured): n_d = 4, p = 4" in block
    assert "input: n_d = 2, p = 2 (h2, h4 corrected)" in block and "output: n_d = 4, p = 4" in block
    assert block.count("passed  rank [[A - I, B_d], [C, C_d]] = n + n_d") == 3
    assert "FAILED" not in block


def test_a_mixed_model_is_shown_with_its_own_conditions(capsys, tmp_path):
    text = ('[observer]\ndisturbance_model = "mixed"\n'
            "disturbance_matrix = [[1, 0, 0, 0], [0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 0, 0]]\n"
            "output_disturbance_matrix = [[0, 0, 0, 0], [0, 0, 1, 0], [0, 0, 0, 0], [0, 0, 0, 1]]\n")
    out = check_output(capsys, tmp_path, text)
    assert "mixed (configured): n_d = 4, p = 4" in out
    assert "poles (disturbance model mixed)" in out


def test_a_refused_model_is_one_line_naming_the_condition(capsys, tmp_path):
    path = tmp_path / "c.toml"
    path.write_text('[observer]\ndisturbance_model = "mixed"\n'
                    "disturbance_matrix = [[1, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1], [0, 0, 0, 0]]\n"
                    "output_disturbance_matrix = [[0, 0, 0, 0], [0, 0, 0, 0], [0, 0, 0, 0], [1, 1, 0, 0]]\n")
    assert main(["check", str(path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "rank [[A - I, B_d], [C, C_d]] = 7 < n + n_d = 8" in err[0]
