"""`qtsd check`: what a configuration means, derived and printed for an engineer to read."""

from __future__ import annotations

import numpy as np

from qtsd.config import Config
from qtsd.control import OffsetFreeMpc, SaturatedLqr
from qtsd.plant.physics import TankParameters, flows_for_setpoint


def setpoint_feasible(h2_m: float, h4_m: float, tanks: TankParameters, config: Config) -> str | None:
    """None when (h2, h4) is a steady state within the flow and level limits, else the reason."""
    lim = config.limits
    if not (lim.level_min_m <= h2_m <= lim.level_max_m and lim.level_min_m <= h4_m <= lim.level_max_m):
        return f"outside the level limits [{lim.level_min_m}, {lim.level_max_m}] m"
    try:
        q, h = flows_for_setpoint(h2_m, h4_m, tanks)
    except ValueError as e:
        return str(e)
    if np.any(q < lim.flow_min_m3s) or np.any(q > lim.flow_max_m3s):
        return f"needs pump flows {np.round(q * 1e6, 3).tolist()} ml/s, outside the flow limits"
    if np.any(h < lim.level_min_m) or np.any(h > lim.level_max_m):
        return f"needs levels {np.round(h, 4).tolist()} m, outside the level limits"
    return None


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
    if isinstance(ctl, OffsetFreeMpc):
        poles = np.sort_complex(ctl.observer_design.poles)
        out.append(f"observer ({config.observer.design}) poles: " + ", ".join(f"{p:.4f}" for p in poles))
        out.append(f"  largest modulus {np.max(np.abs(poles)):.4f}")
        A, B = m.A, m.B
        K = np.linalg.solve(ctl.weights.R + B.T @ ctl.qp.terminal_P @ B, B.T @ ctl.qp.terminal_P @ A)
        out.append(f"controller: MPC, horizon {ctl.qp.N}, {ctl.qp.Nc} free moves; "
                   "unconstrained closed-loop poles (terminal LQR):")
    else:
        K = ctl.K
        out.append("controller: saturated LQR; closed-loop poles:")
    cl = np.sort_complex(np.linalg.eigvals(m.A - m.B @ K))
    out.append("  " + ", ".join(f"{p:.4f}" for p in cl))
    out.append("feasible setpoints (steady states of the model within the level and flow limits, '#'):")
    out += feasible_region_map(config)
    return "\n".join(out)

