"""The QP's shifted set's kept map (mpc.py, MpcQp._by_shifted_map: issue 21's active-cycles) against the
general path, to the bit.

A cycle whose last active set's map refuses tries that set shifted one cycle on (shifted_rows) by its map's
optimality test and then solves its point as certify() and point() do for a guess. The claim
(docs/model.md, 0ba4a58): the plan is the bits the guesses give when they end at that set. The reference
here is a second QP of the same model, horizons and weights, standing where the first stood (the same last
active set, its map kept by prepare()), with the shifted map turned off (its _by_shifted_map answers None):
the general path of the guesses and the dual active-set method. Each cycle the shifted map answered, on
closed loops on the nonlinear plant (eq. (1)) through the setpoint steps of the shipped scenarios, with both
linearisations (a re-linearisation swaps the QP between cycles): the same active set, the same moves and
slacks to the bit.
"""

from __future__ import annotations

import numpy as np
import pytest

from qtsd.config import parse_config
from qtsd.control import OffsetFreeMpc
from qtsd.control.mpc import MpcQp
from qtsd.plant.physics import integrate
from qtsd.scenario import DEFAULT_SCENARIO, load_scenario, parse_scenario
from pathlib import Path

SCENARIOS = Path(__file__).resolve().parents[2] / "config" / "scenarios"
# issue 12's far step, h1 along its 0.19 m limit (as tests/control/test_qp_fast_path.py has it)
FAR_STEP = {"duration_s": 1200.0, "plant": {"initial_levels_m": [0.1211, 0.0935, 0.0899, 0.0675]},
            "setpoint": [{"at_s": 0.0, "h2_m": 0.0935, "h4_m": 0.0675}, {"at_s": 40.0, "h2_m": 0.1425, "h4_m": 0.100},
                         {"at_s": 600.0, "h2_m": 0.06, "h4_m": 0.05}]}


def _general_answer(qp: MpcQp, last_active, args):
    """What the general path answers from where ``qp`` stood: a QP of its model with the same last set and
    kept map, the shifted map off."""
    other = MpcQp(qp.model, qp.N, qp.Nc, qp.weights, qp._built_max_iter, qp.terminal_P, frame=qp.frame)
    other._last_active = last_active
    other.prepare()
    other._by_shifted_map = lambda *a: None
    return other.solve(*args), other._last_active


@pytest.mark.parametrize("linearisation", ["fixed", "target"])
def test_a_shifted_maps_plan_is_the_general_paths_to_the_bit(linearisation):
    config = parse_config({"model": {"linearisation": linearisation}})
    period, compared = config.controller.period_s, 0
    for scenario in (DEFAULT_SCENARIO, load_scenario(SCENARIOS / "unreachable-setpoint.toml"), parse_scenario(FAR_STEP)):
        ctl = OffsetFreeMpc(config)
        truth = config.model.tanks().with_changes(gamma_a=scenario.plant.gamma_a, gamma_b=scenario.plant.gamma_b)
        rng = np.random.default_rng(1)
        h = tuple(scenario.plant.initial_levels_m)
        for k in range(300):
            sp = scenario.setpoint_at((k * period) % scenario.duration_s)
            qp, seen = ctl.qp, []
            solve = qp.solve

            def watched(*args, qp=qp, solve=solve, seen=seen):
                args = [np.array(a, dtype=float) for a in args]  # copies: the reference gets the same inputs
                last = None if qp._last_active is None else qp._last_active.copy()
                sol = solve(*[a.copy() for a in args])
                if sol.shifted_map:
                    seen.append((sol, qp._last_active.copy(), *_general_answer(qp, last, args)))
                return sol

            qp.solve = watched
            r = ctl.step(np.array(h) + rng.normal(0.0, 1e-3, 4), (sp.h2_m, sp.h4_m))
            del qp.solve
            for sol, working, general, general_working in seen:
                compared += 1
                assert general_working is not None and np.array_equal(working, general_working), k
                assert sol.du.tobytes() == general.du.tobytes() and sol.slack.tobytes() == general.slack.tobytes(), \
                    f"cycle {k}: the shifted map's plan differs by {np.abs(sol.du - general.du).max():.3g} ml/s"
            ctl.between_cycles()
            h = integrate(h, r.flows_m3s, truth, period)
    assert compared >= 10, compared  # the shifted map answered, and often enough to mean something
