"""The controller's linear model: operating point, eq. (9) discretised, in scaled units.

Table I is in SI and badly scaled for a QP (ERRATA.md), so everything inside
the controller works in millimetres of level and millilitres per second of
flow. ``LinearModel`` converts at its edges; nothing outside sees the scaling.
The checks that make offset-free control possible (controllability,
Proposition 1, Proposition 4) are done here, when the model is built.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from qtsd.config import Config
from qtsd.errors import DesignError
from qtsd.plant.physics import TankParameters, discretise, linearise, steady_state_levels

LEVEL_SCALE = 1e3  # internal level unit: mm
FLOW_SCALE = 1e6  # internal flow unit: ml/s
CONTROLLED = (1, 3)  # h2 and h4: z = H y


@dataclass(frozen=True)
class LinearModel:
    period_s: float
    operating_levels_m: np.ndarray  # h0
    operating_flows_m3s: np.ndarray  # q0
    Ac: np.ndarray  # continuous, SI
    Bc: np.ndarray
    A: np.ndarray  # discrete, scaled: x[mm] = A x + B u[ml/s] + Bd d[mm]
    B: np.ndarray
    Bd: np.ndarray
    C: np.ndarray
    H: np.ndarray
    # limits in scaled deviation coordinates
    x_min: np.ndarray
    x_max: np.ndarray
    u_min: np.ndarray
    u_max: np.ndarray

    def x_from_levels(self, levels_m) -> np.ndarray:
        return (np.asarray(levels_m, dtype=float) - self.operating_levels_m) * LEVEL_SCALE

    def levels_from_x(self, x) -> np.ndarray:
        return self.operating_levels_m + np.asarray(x) / LEVEL_SCALE

    def u_from_flows(self, flows_m3s) -> np.ndarray:
        return (np.asarray(flows_m3s, dtype=float) - self.operating_flows_m3s) * FLOW_SCALE

    def flows_from_u(self, u) -> np.ndarray:
        return self.operating_flows_m3s + np.asarray(u) / FLOW_SCALE

    def r_from_setpoint(self, setpoint_m) -> np.ndarray:
        return (np.asarray(setpoint_m, dtype=float) - self.operating_levels_m[list(CONTROLLED)]) * LEVEL_SCALE

    @property
    def n_disturbances(self) -> int:
        return self.Bd.shape[1]


def all_true(mask: np.ndarray) -> bool:
    """mask.all() for the controller's hot path: the method's Python wrapper costs ~2 us a
    call, count_nonzero ~0.8 us, and a cycle makes eight such tests."""
    return np.count_nonzero(mask) == mask.size


def _rank(m: np.ndarray) -> int:
    return int(np.linalg.matrix_rank(m, tol=1e-9 * max(1.0, np.abs(m).max())))


def build_linear_model(config: Config) -> LinearModel:
    """Linearise at the configured operating point and check the offset-free conditions.

    Raises DesignError with the condition that failed.
    """
    tanks = config.model.tanks()
    lim = config.limits
    q0 = np.array(config.model.operating_flows_m3s)
    h0 = steady_state_levels(q0, tanks)
    if np.any(q0 < lim.flow_min_m3s) or np.any(q0 > lim.flow_max_m3s):
        raise DesignError(
            f"model.operating_flows_m3s = {q0.tolist()}: outside the flow limits "
            f"[{lim.flow_min_m3s}, {lim.flow_max_m3s}] m^3/s"
        )
    if np.any(h0 < lim.level_min_m) or np.any(h0 > lim.level_max_m):
        raise DesignError(
            f"model.operating_flows_m3s = {q0.tolist()}: infeasible operating point, its steady-state levels "
            f"{np.round(h0, 4).tolist()} m leave the level limits [{lim.level_min_m}, {lim.level_max_m}] m"
        )
    try:
        Ac, Bc = linearise(h0, tanks)
    except ValueError as e:
        raise DesignError(f"model: cannot linearise at h0 = {np.round(h0, 4).tolist()} m: {e}") from None
    Ad, Bd_si = discretise(Ac, Bc, config.controller.period_s)
    A = Ad
    B = Bd_si * (LEVEL_SCALE / FLOW_SCALE)
    Bdist = np.array(config.observer.disturbance_matrix, dtype=float)
    C = np.eye(4)
    H = C[list(CONTROLLED), :]
    n = 4

    ctrb = np.hstack([np.linalg.matrix_power(A, i) @ B for i in range(n)])
    if _rank(ctrb) < n:
        raise DesignError("model: (A, B) is not controllable at the operating point (check gamma_a, gamma_b)")
    obsv = np.vstack([C @ np.linalg.matrix_power(A, i) for i in range(n)])
    if _rank(obsv) < n:
        raise DesignError("model: (A, C) is not observable")
    nd = Bdist.shape[1]
    if nd > 4:
        raise DesignError(f"observer.disturbance_matrix has {nd} columns: Proposition 1 needs n_d <= n_x = 4")
    if _rank(Bdist) < nd:
        raise DesignError(
            "observer.disturbance_matrix: B_d has no full column rank, so the augmented model (13) "
            "is not observable (Proposition 1)"
        )
    hautus = np.block([[A - np.eye(n), Bdist], [C, np.zeros((4, nd))]])
    if _rank(hautus) < n + nd:
        raise DesignError(
            "observer.disturbance_matrix: the augmented model (13) is not observable at lambda = 1 (Proposition 1)"
        )
    if nd != 4:
        raise DesignError(
            f"observer.disturbance_matrix has {nd} columns: offset-free tracking needs n_d = p = 4 (Proposition 3)"
        )
    target = np.block([[A - np.eye(n), B], [H @ C, np.zeros((2, 2))]])
    if _rank(target) < n + 2:
        raise DesignError(
            "model: the target equations (17) are singular: h2 and h4 cannot be set independently "
            "(gamma_a + gamma_b = 1?)"
        )

    return LinearModel(
        period_s=config.controller.period_s,
        operating_levels_m=h0,
        operating_flows_m3s=q0,
        Ac=Ac,
        Bc=Bc,
        A=A,
        B=B,
        Bd=Bdist,
        C=C,
        H=H,
        x_min=(lim.level_min_m - h0) * LEVEL_SCALE,
        x_max=(lim.level_max_m - h0) * LEVEL_SCALE,
        u_min=(lim.flow_min_m3s - q0) * FLOW_SCALE,
        u_max=(lim.flow_max_m3s - q0) * FLOW_SCALE,
    )


TAYLOR_TERMS = 14  # with ||M|| <= 1/2 after scaling, the series' remainder is below 1e-16 relative


def zero_order_hold(A: np.ndarray, B: np.ndarray, period_s: float) -> tuple[np.ndarray, np.ndarray]:
    """physics.discretise (the exact ZOH, exp([[A, B], [0, 0]] T)) in numpy alone, for a cycle's budget.

    scipy's expm runs in scipy's own OpenBLAS, whose threads, idle between calls, take 10-15 ms
    to wake on a loaded machine (measured: 11-15 ms a call against 0.3 ms with one BLAS thread).
    Here: scaling and squaring with a Taylor series (Moler and Van Loan, "Nineteen dubious ways to
    compute the exponential of a matrix, twenty-five years later", SIAM Review 45(1), 2003,
    method 3); tests/control compare it with discretise.
    """
    n, m = B.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n] = A * period_s
    M[:n, n:] = B * period_s
    squarings = max(0, int(np.ceil(np.log2(max(np.abs(M).sum(axis=1).max(), 1e-300) / 0.5))))
    M /= 2.0 ** squarings
    term, E = np.eye(n + m), np.eye(n + m)
    for k in range(1, TAYLOR_TERMS + 1):
        term = term @ M / k
        E += term
    for _ in range(squarings):
        E = E @ E
    return E[:n, :n], E[:n, n:]


def linear_model_at(model: LinearModel, tanks: TankParameters, limits, flows_m3s) -> LinearModel:
    """``model`` re-linearised at the steady state of eq. (5) for ``flows_m3s`` (clipped to the flow
    limits), eq. (9) per ERRATA.md, and re-discretised at its period: the successive linearisation.

    Everything but the operating point, (A, B) and the limits in deviation coordinates is
    ``model``'s own (B_d, C, H). The checks of build_linear_model are not repeated: controllability
    and the target equations (17) depend on the split ratios, not on where the model is linearised,
    and every steady state with flows within the limits has h1 > h2 > 0 and h3 > h4 > 0.
    """
    q0 = np.minimum(np.maximum(np.asarray(flows_m3s, dtype=float), limits.flow_min_m3s), limits.flow_max_m3s)
    h0 = steady_state_levels(q0, tanks)
    Ac, Bc = linearise(h0, tanks)
    A, B_si = zero_order_hold(Ac, Bc, model.period_s)
    return replace(
        model, operating_levels_m=h0, operating_flows_m3s=q0, Ac=Ac, Bc=Bc, A=A, B=B_si * (LEVEL_SCALE / FLOW_SCALE),
        x_min=(limits.level_min_m - h0) * LEVEL_SCALE, x_max=(limits.level_max_m - h0) * LEVEL_SCALE,
        u_min=(limits.flow_min_m3s - q0) * FLOW_SCALE, u_max=(limits.flow_max_m3s - q0) * FLOW_SCALE,
    )
