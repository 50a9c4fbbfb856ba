"""`qtsd check`: what a configuration means, derived and printed for an engineer to read."""

from __future__ import annotations

import numpy as np

from qtsd.config import DISTURBANCE_MODELS, Config
from qtsd.control import OffsetFreeMpc, SaturatedLqr
from qtsd.control.model import (FLOW_SCALE, LEVEL_SCALE, LinearModel, disturbance_matrices, observed_levels,
                                offset_free_conditions)
from qtsd.plant.physics import setpoint_feasible


def mpc_closed_loop(ctl: OffsetFreeMpc) -> np.ndarray:
    """The unconstrained closed loop of plant, observer and MPC, as one matrix.

    State [x; z; u_prev]: the plant (the model itself, no disturbance, r = 0), the observer's
    z = [x_hat; d_hat] after its correction, and the flow applied last cycle (the QP's Delta-u
    term makes it a state). With no limit active the QP's solution is the linear law
    u = u_s + K_x (x_hat - x_s) + K_e (u_prev - u_s) with the target (x_s, u_s) linear in d_hat.
    """
    m, obs, qp = ctl.model, ctl.observer_design, ctl.qp
    n, nz = 4, obs.Aa.shape[0]
    Kx, Ke = qp.unconstrained_gains()  # the first free move per unit dx0 and per unit u_prev - u_s
    from_d = ctl.targets.per_disturbance  # [x_s; u_s] per unit d_hat (r = 0)
    Fx, Fu = from_d[:n], from_d[n:]
    Lz = np.hstack([Kx, (np.eye(2) - Ke) @ Fu - Kx @ Fx])  # u = Lz z + Ke u_prev
    Cm = m.C[list(obs.observed)]
    J = np.eye(nz) - obs.M @ obs.Ca
    # x(k) = A x + B u;  z(k) = J (Aa z + Ba u) + M Cm x(k);  u(k) = Lz z(k) + Ke u
    rows_x = np.hstack([m.A, np.zeros((n, nz)), m.B])
    rows_z = np.hstack([obs.M @ Cm @ m.A, J @ obs.Aa, J @ obs.Ba + obs.M @ Cm @ m.B])
    rows_u = np.hstack([Lz @ rows_z[:, :n], Lz @ rows_z[:, n:n + nz], Lz @ rows_z[:, n + nz:] + Ke])
    return np.vstack([rows_x, rows_z, rows_u])


def steady_state_gain(model: LinearModel) -> np.ndarray:
    """d(h2, h4)/d(q_a, q_b) of the linear model at steady state, in m per m^3/s (s/m^2)."""
    G = model.H @ np.linalg.solve(np.eye(4) - model.A, model.B)  # mm per ml/s
    return G * (FLOW_SCALE / LEVEL_SCALE)


def condition_lines(config: Config, model: LinearModel) -> list[str]:
    """For each disturbance model, the offset-free conditions passed or failed."""
    out = ["offset-free conditions per disturbance model (Pannocchia & Rawlings 2003; "
           "Maeder, Borrelli & Morari 2009):"]
    kinds = [k for k in DISTURBANCE_MODELS if k != "mixed" or config.observer.disturbance_model == "mixed"]
    for kind in kinds:
        if kind == config.observer.disturbance_model:
            observer = config.observer
        else:
            observer = config.observer.model_copy(update={"disturbance_model": kind, "disturbance_matrix": None,
                                                          "output_disturbance_matrix": None})
        Bd, Cd = disturbance_matrices(observer, model.B)
        observed = observed_levels(Bd.shape[1])
        conditions = offset_free_conditions(model.A, model.C, Bd, Cd, observed)
        p = len(observed) if observed is not None else 4
        mark = " (configured)" if kind == config.observer.disturbance_model else ""
        out.append(f"  {kind}{mark}: n_d = {Bd.shape[1]}, p = {p} "
                   f"({', '.join(f'h{i + 1}' for i in (observed or range(4)))} corrected)")
        out += [f"    {'passed' if c.passed else 'FAILED'}  {c.name}" for c in conditions]
    return out


def feasible_region_map(config: Config, columns: int = 34, rows: int = 17) -> list[str]:
    """ASCII map of the steady-state setpoints (h2 across, h4 up) the model can hold within limits."""
    lim, tanks = config.limits, config.model.tanks()
    h2s = np.linspace(lim.level_min_m, lim.level_max_m, columns)
    h4s = np.linspace(lim.level_min_m, lim.level_max_m, rows)
    lines = []
    for h4 in h4s[::-1]:
        cells = "".join("#" if setpoint_feasible(h2, h4, tanks, config) is None else "." for h2 in h2s)
        lines.append(f"  h4 {h4 * 1e3:5.0f} mm |{cells}")
    lines.append("              +" + "-" * columns)
    lines.append(f"               h2 {h2s[0] * 1e3:.0f} mm {'':>{columns - 22}} {h2s[-1] * 1e3:.0f} mm")
    return lines


def _matrix(name: str, m: np.ndarray, fmt: str = "{:11.4g}") -> list[str]:
    rows = [" ".join(fmt.format(v) for v in row) for row in np.atleast_2d(m)]
    return [f"  {name} ="] + [f"    [{r} ]" for r in rows]


def describe(config: Config, ctl: OffsetFreeMpc | SaturatedLqr) -> str:
    m = ctl.model
    out = [f"configuration valid: controller {config.controller.kind}, period {m.period_s:g} s"]
    out.append("operating point (eq. 5 at the configured flows):")
    out.append(f"  flows q0 = {np.round(m.operating_flows_m3s * 1e6, 4).tolist()} ml/s")
    out.append(f"  levels h0 = {np.round(m.operating_levels_m, 4).tolist()} m")
    out.append("continuous model (eq. 9, corrected), SI: x [m], u [m^3/s], t [s]")
    out += _matrix("Ac", m.Ac) + _matrix("Bc", m.Bc)
    out.append(f"discrete model (exact ZOH at {m.period_s:g} s), scaled: x [mm], u [ml/s]")
    out += _matrix("A", m.A, "{:9.5f}") + _matrix("B", m.B, "{:9.5f}")
    G = steady_state_gain(m)
    det = float(np.linalg.det(G))
    out.append("steady-state gain of the model, d(h2, h4)/d(q_a, q_b) [mm per ml/s]:")
    out += _matrix("G", G * (LEVEL_SCALE / FLOW_SCALE), "{:9.4f}")
    out.append(f"  det G = {det:.4g} s^2/m^4: sign {'+' if det > 0 else '-'} "
               f"(1 - gamma_a - gamma_b = {1 - config.model.gamma_a - config.model.gamma_b:+.3f}); a plant whose "
               "sign differs is driven the wrong way")
    if isinstance(ctl, OffsetFreeMpc):
        poles = np.sort_complex(ctl.observer_design.poles)
        out.append(f"observer ({config.observer.design}) poles (disturbance model {m.disturbance_model}): "
                   + ", ".join(f"{p:.4f}" for p in poles))
        out.append(f"  largest modulus {np.max(np.abs(poles)):.4f}")
        cl = np.sort_complex(np.linalg.eigvals(mpc_closed_loop(ctl)))
        out.append(f"controller: MPC, horizon {ctl.qp.N}, {ctl.qp.Nc} free moves; poles of the unconstrained "
                   f"closed loop (plant, observer and MPC, with the previous input as a state; {len(cl)}):")
        out.append("  " + ", ".join(f"{p:.4f}" for p in cl))
        out.append(f"  largest modulus {np.max(np.abs(cl)):.4f}")
        P = ctl.qp.terminal_P
        K = np.linalg.solve(ctl.weights.R + m.B.T @ P @ m.B, m.B.T @ P @ m.A)
        lqr = np.sort_complex(np.linalg.eigvals(m.A - m.B @ K))
        out.append("  (the terminal weight's LQR alone, not the MPC's loop: "
                   + ", ".join(f"{p:.4f}" for p in lqr) + ")")
        out += condition_lines(config, m)
    else:
        cl = np.sort_complex(np.linalg.eigvals(m.A - m.B @ ctl.K))
        out.append("controller: saturated LQR; closed-loop poles (unsaturated):")
        out.append("  " + ", ".join(f"{p:.4f}" for p in cl))
    out.append("feasible setpoints (steady states of the model within the level and flow limits, '#'):")
    out += feasible_region_map(config)
    return "\n".join(out)

