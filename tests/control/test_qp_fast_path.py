"""The QP's fast paths (mpc.py: UNCONSTRAINED, ACTIVE_SET by a guess or the dual active-set method, the
reduced QP in PIQP) give the full QP's solution.

The reference is built here, apart from the code under test: PIQP solves the full QP (G with all its
level-limit rows) at tolerances of 1e-12, and its active set (a dual above its slack) is then solved
exactly as the KKT system [[Hq, -A_W'], [A_W, 0]] of the full QP by np.linalg.solve, whose conditions
(multipliers >= 0, every row and bound held) are checked here too (Nocedal & Wright, Numerical
Optimization, 2nd ed., Theorem 16.4). PIQP's own answer is only within ~1e-4 ml/s of it.

States: closed loops on the nonlinear plant (eq. (1), qtsd.plant.physics.integrate) with sensor
noise and the setpoint steps of shipped scenarios, for every disturbance model and both
linearisations (model.linearisation "fixed" and "target"), including the far step of issue 12
where h1 runs along its 0.19 m limit; and random states from the operating point to beyond the
level limits, with random targets; and the cycles of `qtsd bench --relinearise` (random reachable
setpoints, a re-linearisation after most), where the guesses go round. A few hundred in the fast
lane, thousands in the slow lane.
"""

import numpy as np
import piqp
import pytest

from helpers.qp_states import constrained_states
from qtsd.config import parse_config
from qtsd.control import OffsetFreeMpc, mpc
from qtsd.control.mpc import ACTIVE_SET, PIQP_SOLVED, UNCONSTRAINED
from qtsd.plant.physics import integrate
from qtsd.scenario import DEFAULT_SCENARIO, load_scenario
from pathlib import Path

SCENARIOS = Path(__file__).resolve().parents[2] / "config" / "scenarios"
# mixed: as in test_disturbance_models, state disturbances on T1 and T3, output disturbances on h2, h4
MIXED = {"disturbance_model": "mixed",
         "disturbance_matrix": [[1, 0, 0, 0], [0, 0, 0, 0], [0, 1, 0, 0], [0, 0, 0, 0]],
         "output_disturbance_matrix": [[0, 0, 0, 0], [0, 0, 1, 0], [0, 0, 0, 0], [0, 0, 0, 1]]}

ML_S = 1e-9  # the bound, ml/s, on every planned move
MODELS = ("state", "input", "output", "mixed")
LINEARISATIONS = ("fixed", "target")


def config_for(model: str, linearisation: str):
    observer = MIXED if model == "mixed" else {"disturbance_model": model}
    return parse_config({"observer": observer, "model": {"linearisation": linearisation}})


def exact_reference(qp, problem) -> np.ndarray:
    """The full QP's solution: PIQP's active set at 1e-12, its KKT system solved and checked here."""
    solver = piqp.DenseSolver()
    s = solver.settings
    s.verbose = False
    s.eps_abs = s.eps_rel = s.eps_duality_gap_abs = s.eps_duality_gap_rel = 1e-12
    s.max_iter = 400
    solver.setup(np.asfortranarray(qp.Hq), problem.c, None, None, np.asfortranarray(qp.G),
                 problem.h_l, problem.h_u, problem.x_l, problem.x_u)
    assert solver.solve() in (piqp.PIQP_SOLVED, piqp.PIQP_MAX_ITER_REACHED)
    r, nz, G = solver.result, qp.Hq.shape[0], qp.G
    eye = np.eye(nz)
    finite_l, finite_u = np.isfinite(problem.h_l), np.isfinite(problem.h_u)
    # every constraint as a row of A z >= b, and which of them PIQP holds active
    A = np.vstack([G[finite_l], -G[finite_u], eye[np.isfinite(problem.x_l)], -eye[np.isfinite(problem.x_u)]])
    b = np.concatenate([problem.h_l[finite_l], -problem.h_u[finite_u], problem.x_l[np.isfinite(problem.x_l)],
                        -problem.x_u[np.isfinite(problem.x_u)]])
    dual = np.concatenate([r.z_l[finite_l], r.z_u[finite_u], r.z_bl[np.isfinite(problem.x_l)],
                           r.z_bu[np.isfinite(problem.x_u)]])
    slack = np.concatenate([r.s_l[finite_l], r.s_u[finite_u], r.s_bl[np.isfinite(problem.x_l)],
                            r.s_bu[np.isfinite(problem.x_u)]])
    W = np.flatnonzero(dual > slack)
    kkt = np.block([[qp.Hq, -A[W].T], [A[W], np.zeros((W.size, W.size))]])
    solution = np.linalg.solve(kkt, np.concatenate([-problem.c, b[W]]))
    z, lam = solution[:nz], solution[nz:]
    assert np.all(lam >= -1e-9), "the reference's active set is not optimal"
    assert np.all(A @ z - b >= -1e-9), "the reference breaks a constraint"
    assert np.abs(z - r.x).max() < 1e-3  # the polished point is PIQP's, a little closer to exact
    return z


def assert_exact(qp, plan_du, problem):
    """The plan's moves (ml/s) against the reference's, over the whole horizon."""
    ref = exact_reference(qp, problem)
    ref_du = (qp.T @ ref[:2 * qp.Nc]).reshape(qp.N, 2)
    np.testing.assert_allclose(plan_du, ref_du, rtol=0, atol=ML_S)


class Recording:
    """The QP's solutions as solve() returns them (the step's flows are these, clipped to the pumps' limits)."""

    def __init__(self, ctl):
        self.ctl, self.solutions = ctl, []
        self._solve = ctl.qp.solve

    def __call__(self, *args):
        sol = self._solve(*args)
        self.solutions.append(sol)
        return sol


def closed_loop(config, scenario, cycles: int, rng_seed: int):
    """(status, plan du, the QP) per cycle of the controller on the nonlinear plant with the scenario's
    setpoints and gammas, noise 1 mm: the QPs a run meets, setpoint steps included."""
    ctl = OffsetFreeMpc(config)
    truth = config.model.tanks().with_changes(gamma_a=scenario.plant.gamma_a, gamma_b=scenario.plant.gamma_b)
    rng = np.random.default_rng(rng_seed)
    h, period, out = tuple(scenario.plant.initial_levels_m), config.controller.period_s, []
    for k in range(cycles):
        sp = scenario.setpoint_at((k * period) % scenario.duration_s)
        qp = ctl.qp  # the model in use this step (a re-linearisation swaps it between cycles)
        recording = Recording(ctl)
        qp.solve = recording
        r = ctl.step(np.array(h) + rng.normal(0.0, 1e-3, 4), (sp.h2_m, sp.h4_m))
        del qp.solve
        sol = recording.solutions[0]
        out.append((sol, qp, qp.problem()))
        ctl.between_cycles()
        h = integrate(h, r.flows_m3s, truth, period)
    return out


FAR_STEP = {"duration_s": 1200.0, "plant": {"initial_levels_m": [0.1211, 0.0935, 0.0899, 0.0675]},
            "setpoint": [{"at_s": 0.0, "h2_m": 0.0935, "h4_m": 0.0675}, {"at_s": 40.0, "h2_m": 0.1425, "h4_m": 0.100},
                         {"at_s": 600.0, "h2_m": 0.06, "h4_m": 0.05}]}


def _scenarios():
    from qtsd.scenario import parse_scenario

    return [DEFAULT_SCENARIO, load_scenario(SCENARIOS / "unreachable-setpoint.toml"), parse_scenario(FAR_STEP)]


def _count(seen: dict, sol) -> None:
    """The paths seen: each status, "dual" for the ACTIVE_SET answers the dual active-set method found,
    "kept" for those the last active set's map (kept between cycles) gave, "shifted" for those of that set
    shifted one cycle on (its map's test, then its point solved as a guess's)."""
    assert sol.status in seen, sol.status
    seen[sol.status] += 1
    seen["dual"] += sol.dual_steps > 0
    seen["kept"] = seen.get("kept", 0) + (sol.kept_map and not sol.shifted_map)
    seen["shifted"] = seen.get("shifted", 0) + sol.shifted_map


def _check_loops(models, linearisations, cycles):
    seen = {UNCONSTRAINED: 0, ACTIVE_SET: 0, PIQP_SOLVED: 0, "dual": 0}
    for model in models:
        for lin in linearisations:
            for i, scenario in enumerate(_scenarios()):
                for sol, qp, problem in closed_loop(config_for(model, lin), scenario, cycles, 7 + i):
                    _count(seen, sol)
                    assert_exact(qp, sol.du, problem)
    return seen


def test_closed_loop_plans_are_the_full_qps_solution_for_each_disturbance_model():
    # 80 cycles of each scenario from its start: the first setpoint steps, the pumps on their limits
    seen = _check_loops(MODELS, ("fixed",), 80)
    assert seen[UNCONSTRAINED] and seen[ACTIVE_SET] and seen["kept"] and seen["shifted"], seen


def test_closed_loop_plans_are_the_full_qps_solution_with_successive_linearisation():
    seen = _check_loops(("state",), ("target",), 160)
    assert seen[UNCONSTRAINED] and seen[ACTIVE_SET] and seen["kept"] and seen["shifted"], seen


@pytest.mark.slow
def test_thousands_of_closed_loop_plans_are_the_full_qps_solution():
    # every disturbance model, both linearisations, three scenarios, 300 cycles each: 7,200 QPs. Since
    # the dual active-set method, none of them goes to PIQP (test_without_guesses... covers that path).
    seen = _check_loops(MODELS, LINEARISATIONS, 300)
    assert seen[UNCONSTRAINED] and seen[ACTIVE_SET] and seen["dual"], seen


def relinearising_loop(config, cycles: int):
    """The QP's answer per cycle of `qtsd bench --relinearise`'s run: the perfect-model plant stepping
    between random reachable setpoints every RELINEARISE_STEP_CYCLES cycles, a re-linearisation after
    most steps; the cycles where the guessed active sets went round and PIQP used to be called."""
    from qtsd.tools.bench.controller import RELINEARISE_STEP_CYCLES, relinearise_setpoints

    ctl = OffsetFreeMpc(config)
    tanks, period = config.model.tanks(), config.controller.period_s
    setpoints = relinearise_setpoints(config, cycles // RELINEARISE_STEP_CYCLES + 1)
    h, out = tuple(ctl.model.operating_levels_m), []
    for k in range(cycles):
        qp = ctl.qp
        r = ctl.step(h, setpoints[k // RELINEARISE_STEP_CYCLES])
        out.append((qp.last, qp, qp.problem(), r.relinearised))
        ctl.between_cycles()
        h = integrate(h, r.flows_m3s, tanks, period)
    return out


def _check_relinearising(cycles: int):
    dual = relinearised = shifted = 0
    for sol, qp, problem, switched in relinearising_loop(config_for("state", "target"), cycles):
        assert sol.solved and sol.piqp_solves == 0, sol.status
        if sol.status != UNCONSTRAINED:
            assert_exact(qp, sol.du, problem)
        dual += sol.dual_steps > 0
        relinearised += switched
        shifted += sol.shifted_map
    assert shifted, "no cycle found its active set by the shifted set's kept map"
    return dual, relinearised


def test_relinearising_cycles_plans_are_the_full_qps_solution_without_piqp():
    # 750 cycles: 15 setpoint steps and the re-linearisations after them, where PIQP was called
    # before the dual active-set method
    _, relinearised = _check_relinearising(750)
    assert relinearised >= 15, relinearised


def test_with_one_guess_the_dual_method_ends_the_relinearising_cycles_at_the_full_qps_solution(monkeypatch):
    # The guesses (flow bounds first) now find the active set of all but one of the bench's 2,000 cycles;
    # with a single guess the dual active-set method walks from it on the same cycles' QPs.
    monkeypatch.setattr(mpc, "GUESSES", 1)
    dual, relinearised = _check_relinearising(300)
    assert dual >= 5 and relinearised >= 5, (dual, relinearised)


@pytest.mark.slow
def test_the_relinearise_benchs_2000_cycles_plans_are_the_full_qps_solution_without_piqp():
    dual, relinearised = _check_relinearising(2000)
    assert dual >= 1 and relinearised >= 50, (dual, relinearised)


def _check_random(model: str, count: int, seed: int):
    ctl = OffsetFreeMpc(config_for(model, "fixed"))
    qp, seen = ctl.qp, {UNCONSTRAINED: 0, ACTIVE_SET: 0, PIQP_SOLVED: 0, "dual": 0}
    for state in constrained_states(ctl.model, count, seed):
        sol = qp.solve(*state)
        assert sol.solved
        _count(seen, sol)
        assert_exact(qp, sol.du, qp.problem())
    return seen


@pytest.mark.parametrize("model", MODELS)
def test_random_states_plans_are_the_full_qps_solution(model):
    seen = _check_random(model, 60, 5)
    assert seen[UNCONSTRAINED] and seen[ACTIVE_SET] + seen[PIQP_SOLVED], seen


@pytest.mark.slow
@pytest.mark.parametrize("model", MODELS)
def test_thousands_of_random_states_plans_are_the_full_qps_solution(model):
    seen = _check_random(model, 1000, 11)
    assert seen[UNCONSTRAINED] and seen[ACTIVE_SET] and seen["dual"], seen


def test_without_guesses_every_constrained_qp_goes_to_piqp_and_gives_the_same_plan():
    ctl = OffsetFreeMpc(config_for("state", "fixed"))
    qp = ctl.qp
    states = list(constrained_states(ctl.model, 40, 21))
    guessed = [qp.solve(*s) for s in states]
    qp.certify_guesses = False
    direct = [qp.solve(*s) for s in states]
    assert any(g.status == ACTIVE_SET for g in guessed)
    for g, d in zip(guessed, direct):
        assert d.status in (UNCONSTRAINED, PIQP_SOLVED) and (d.piqp_solves > 0) == (d.status == PIQP_SOLVED)
        np.testing.assert_allclose(g.du, d.du, rtol=0, atol=ML_S)
