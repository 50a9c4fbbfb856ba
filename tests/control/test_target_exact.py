"""The constrained target (target.py) is its QP's exact solution, by the last cycle's active set or PIQP's.

The reference is built here: PIQP solves each stage's QP (min 1/2 z'Pz + c'z over z = [u; s], the
level rows, the flow bounds, s >= 0, and with a priority the second stage's equality) at tolerances
of 1e-12, and its active set (a dual above its slack) is solved as the KKT system
[[P, -A_W'], [A_W, 0]] by np.linalg.solve, whose conditions (multipliers >= 0, every row held) are
checked here (Nocedal & Wright, Numerical Optimization, 2nd ed., Theorem 16.4). States: the
constrained targets of `qtsd bench --relinearise`'s run (re-linearised models, limits that clip the
setpoint) and random disturbance estimates and setpoints. Without a priority only: with one, every
stage is still PIQP's (target.py says why).
"""

import numpy as np
import piqp
import pytest

from qtsd.config import parse_config
from qtsd.control import OffsetFreeMpc
from qtsd.plant.physics import integrate

ML_S = 1e-9  # the bound, ml/s, on the target's flows


def reference_stage(P, c, Gm, h_l, h_u, x_l, x_u, equality=None, held=None, polish=True) -> np.ndarray:
    solver = piqp.DenseSolver()
    s = solver.settings
    s.verbose = False
    s.eps_abs = s.eps_rel = s.eps_duality_gap_abs = s.eps_duality_gap_rel = 1e-12
    s.max_iter = 400
    solver.setup(P, c, None if equality is None else np.asfortranarray(equality), held, np.asfortranarray(Gm),
                 h_l, h_u, x_l, x_u)
    assert solver.solve() in (piqp.PIQP_SOLVED, piqp.PIQP_MAX_ITER_REACHED)
    r = solver.result
    if not polish:
        return r.x.copy()
    eye = np.eye(6)
    A = np.vstack([Gm[:4], -Gm[4:], eye[:2], -eye[:2], eye[2:]])
    b = np.concatenate([h_l[:4], -h_u[4:], x_l[:2], -x_u[:2], np.zeros(4)])
    dual = np.concatenate([r.z_l[:4], r.z_u[4:], r.z_bl[:2], r.z_bu[:2], r.z_bl[2:]])
    slack = np.concatenate([r.s_l[:4], r.s_u[4:], r.s_bl[:2], r.s_bu[:2], r.s_bl[2:]])
    W = np.flatnonzero(dual > slack)
    rows, rhs = A[W], b[W]
    if equality is not None:
        rows, rhs = np.vstack([rows, equality]), np.concatenate([rhs, held])
    k = rows.shape[0]
    kkt = np.block([[P, -rows.T], [rows, np.zeros((k, k))]])
    solution = np.linalg.solve(kkt, np.concatenate([-c, rhs]))
    z, lam = solution[:6], solution[6:6 + W.size]
    assert np.all(lam >= -1e-6), "the reference's active set is not optimal"
    assert np.all(A @ z - b >= -1e-9), "the reference breaks a constraint"
    return z


def reference_target(tc, d_hat, r, polish_last: bool = True) -> np.ndarray:
    """The target's flows (ml/s) by the reference, stage after stage as target.py chains them (a priority's
    first stage, loose along the other output, by PIQP's point; the last one exactly)."""
    m, u = tc.model, None
    x_l, x_u = tc._bounds
    for i, (P, HGW, equality) in enumerate(tc._stages):
        c, h_l, h_u = tc._vectors(d_hat, r, HGW)
        held = None if equality is None else np.array([tc._HG[tc._first] @ u])
        z = reference_stage(np.asarray(P), c, np.asarray(tc._Gm), h_l, h_u, x_l, x_u, equality, held,
                            polish=polish_last and i == len(tc._stages) - 1)
        u = np.clip(z[:2], m.u_min, m.u_max)
    return u


def relinearising_targets(config, cycles: int):
    """(calculator, d_hat, r) of every constrained target in the bench's re-linearising run."""
    from qtsd.tools.bench.controller import RELINEARISE_STEP_CYCLES, relinearise_setpoints

    ctl = OffsetFreeMpc(config)
    setpoints = relinearise_setpoints(config, cycles // RELINEARISE_STEP_CYCLES + 1)
    h, out = tuple(ctl.model.operating_levels_m), []
    for k in range(cycles):
        tc = ctl.targets
        compute = tc.compute

        def recording(d_hat, r, tc=tc, compute=compute):
            target = compute(d_hat, r)
            if target.clipped:
                out.append((tc, d_hat.copy(), r.copy(), target))
            return target

        tc.compute = recording
        res = ctl.step(h, setpoints[k // RELINEARISE_STEP_CYCLES])
        del tc.compute
        ctl.between_cycles()
        h = integrate(h, res.flows_m3s, config.model.tanks(), config.controller.period_s)
    return out


def test_the_relinearising_runs_constrained_targets_are_exact():
    seen = relinearising_targets(parse_config({"model": {"linearisation": "target"}}), 600)
    assert len(seen) >= 20
    for tc, d_hat, r, target in seen:
        np.testing.assert_allclose(target.u, reference_target(tc, d_hat, r), rtol=0, atol=ML_S)


def test_random_constrained_targets_are_exact_and_the_same_whichever_cycle_came_before():
    ctl = OffsetFreeMpc(parse_config({}))
    tc, rng = ctl.targets, np.random.default_rng(4)
    cases = [(rng.normal(0.0, 3.0, 4), rng.uniform(-80.0, 120.0, 2)) for _ in range(150)]
    clipped = 0
    for d_hat, r in cases:
        target = tc.compute(d_hat, r)
        if target.clipped:
            clipped += 1
            np.testing.assert_allclose(target.u, reference_target(tc, d_hat, r), rtol=0, atol=ML_S)
    assert clipped >= 50
    # the same targets in the other order, each after a reset: what came before moves no flow
    for d_hat, r in reversed(cases[-20:]):
        again = tc.compute(d_hat, r)
        tc.reset()
        np.testing.assert_allclose(again.u, tc.compute(d_hat, r).u, rtol=0, atol=ML_S)
