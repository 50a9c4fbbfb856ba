"""The controller's linear model: operating point, eq. (9) discretised, in scaled units.

Table I is in SI and badly scaled for a QP (ERRATA.md), so everything inside
the controller works in millimetres of level and millilitres per second of
flow. ``LinearModel`` converts at its edges; nothing outside sees the scaling.
The checks that make offset-free control possible (controllability,
Proposition 1, Proposition 4) are done here, when the model is built.
"""

from __future__ import annotations

import math
from dataclasses import MISSING, dataclass, field, fields, replace
from typing import Any, Callable

import numpy as np

from qtsd.config import Config
from qtsd.errors import DesignError
from qtsd.plant.physics import TankParameters, discretise, linearise, steady_state_levels

LEVEL_SCALE = 1e3  # internal level unit: mm
FLOW_SCALE = 1e6  # internal flow unit: ml/s
CONTROLLED = (1, 3)  # h2 and h4: z = H y


@dataclass(frozen=True)
class LinearModel:
    """The discrete model at an operating point, scaled (mm, ml/s), with its limits in deviation coordinates."""
    period_s: float
    operating_levels_m: np.ndarray  # h0
    operating_flows_m3s: np.ndarray  # q0
    Ac: np.ndarray  # continuous, SI
    Bc: np.ndarray
    A: np.ndarray  # discrete, scaled: x[mm] = A x + B u[ml/s] + Bd d, y = C x + Cd d
    B: np.ndarray
    Bd: np.ndarray  # 4 x n_d
    C: np.ndarray
    H: np.ndarray
    # limits in scaled deviation coordinates
    x_min: np.ndarray
    x_max: np.ndarray
    u_min: np.ndarray
    u_max: np.ndarray
    Cd: np.ndarray = None  # type: ignore[assignment]  # set from B_d's shape by __post_init__; 4 x n_d, the disturbance on the measured levels (zero but for output/mixed)
    disturbance_model: str = "state"
    # The levels the observer corrects with: all four when n_d = 4, h2 and h4 when n_d = 2 (n_d = p).
    observed: tuple[int, ...] = (0, 1, 2, 3)
    _controlled_levels_m: np.ndarray = field(init=False, repr=False, compare=False)
    # h0 and q0 as floats, for the step's two conversions (scaled_deviation)
    _levels_list_m: list = field(init=False, repr=False, compare=False)
    _flows_list_m3s: list = field(init=False, repr=False, compare=False)
    # B_d d and C_d d of every step, as ``@`` computes them (mat_vec)
    Bd_times: Callable[[Any], np.ndarray] = field(init=False, repr=False, compare=False)
    Cd_times: Callable[[Any], np.ndarray] = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        if self.Cd is None:
            object.__setattr__(self, "Cd", np.zeros((4, self.Bd.shape[1])))
        # h2 and h4 of h0, for r_from_setpoint every cycle (a list index costs ~3 us a call)
        object.__setattr__(self, "_controlled_levels_m", self.operating_levels_m[list(CONTROLLED)])
        object.__setattr__(self, "_levels_list_m", self.operating_levels_m.tolist())
        object.__setattr__(self, "_flows_list_m3s", self.operating_flows_m3s.tolist())
        object.__setattr__(self, "Bd_times", mat_vec(self.Bd))
        object.__setattr__(self, "Cd_times", mat_vec(self.Cd))

    def x_from_levels(self, levels_m) -> np.ndarray:
        """Levels (m) as the scaled deviation from h0 (mm)."""
        return (np.asarray(levels_m, dtype=float) - self.operating_levels_m) * LEVEL_SCALE

    def levels_from_x(self, x) -> np.ndarray:
        """A scaled deviation (mm) as levels (m)."""
        return self.operating_levels_m + np.asarray(x) / LEVEL_SCALE

    def u_from_flows(self, flows_m3s) -> np.ndarray:
        """Flows (m^3/s) as the scaled deviation from q0 (ml/s)."""
        return (np.asarray(flows_m3s, dtype=float) - self.operating_flows_m3s) * FLOW_SCALE

    def flows_from_u(self, u) -> np.ndarray:
        """A scaled deviation (ml/s) as flows (m^3/s)."""
        return self.operating_flows_m3s + np.asarray(u) / FLOW_SCALE

    def measured_x(self, levels_m) -> tuple[np.ndarray, bool]:
        """x_from_levels of the four measured levels, and whether every entry is finite (False may also
        mean a sum of them overflowed: the caller then tests each entry)."""
        return scaled_deviation(levels_m, self._levels_list_m, LEVEL_SCALE, self.x_from_levels)

    def applied_u(self, flows_m3s) -> tuple[np.ndarray, bool]:
        """u_from_flows of the two applied flows, and whether both are finite (as measured_x)."""
        return scaled_deviation(flows_m3s, self._flows_list_m3s, FLOW_SCALE, self.u_from_flows)

    def r_from_setpoint(self, setpoint_m) -> np.ndarray:
        """The (h2, h4) setpoint (m) as the scaled deviation r of (17) (mm)."""
        return (np.asarray(setpoint_m, dtype=float) - self._controlled_levels_m) * LEVEL_SCALE

    @property
    def n_disturbances(self) -> int:
        """n_d, the number of disturbance states."""
        return self.Bd.shape[1]


def scaled_deviation(values, origin: list, scale: float, convert: Callable) -> tuple[np.ndarray, bool]:
    """(values - origin) * scale per entry in floats, and whether the entries' sum is finite (every entry
    is then finite). The same floats as numpy's ``(np.asarray(values, dtype=float) - origin) * scale``: the
    same conversion to a double, one IEEE subtraction and one product each, at a third of its cost on four
    values (numpy's overhead, not the work; tests/control/test_products.py). Anything but a sequence of
    len(origin) numbers (None for a lost level, a matrix) goes to ``convert``, numpy's way."""
    if values.__class__ is np.ndarray:
        values = values.tolist()
    try:
        if len(values) == len(origin):
            scaled = [(float(v) - o) * scale for v, o in zip(values, origin)]
            return np.array(scaled), -math.inf < sum(scaled) < math.inf
    except (TypeError, ValueError):
        pass
    array = convert(values)
    return array, all_finite(array) if array.shape == (len(origin),) else False


def mat_vec(matrix: np.ndarray) -> Callable[[Any], np.ndarray]:
    """``v -> matrix @ v`` by the cheapest call that gives the same floats.

    For a C-contiguous matrix, ndarray.dot makes the same BLAS call as ``@`` for a vector (the same
    bits: tests/control/test_products.py) at half the cost: ``@`` goes through numpy's ufunc
    machinery, about 1 us a product, and a cycle makes nine or more. Any other layout keeps ``@``,
    whose BLAS call for a strided matrix is another one (its sums round otherwise)."""
    return matrix.dot if matrix.flags.c_contiguous else matrix.__matmul__


def frozen_made(cls, defaults: dict, values: dict):
    """An instance of the frozen dataclass ``cls`` with ``values``, the fields not given taking ``defaults``
    (every field not in ``values`` must be there): what ``cls(**values)`` makes, without its __init__, which
    sets each field by object.__setattr__ (about 0.25 us a field; 7 us for a StepResult's 30). For the
    controller's per-step results only; tests/control/test_products.py holds it to the constructor."""
    made = object.__new__(cls)
    made.__dict__.update(defaults)
    made.__dict__.update(values)
    return made


def plain_defaults(cls) -> dict:
    """The fields of dataclass ``cls`` that have a plain default, with it (frozen_made's ``defaults``)."""
    return {f.name: f.default for f in fields(cls) if f.default is not MISSING}


def all_finite(vector: np.ndarray) -> bool:
    """Every entry of a short vector finite, tested in floats: 0.4 us, where np.isfinite and a count or
    a sum's reduction cost 1.5-2 us (numpy's overhead, not the work, on four values)."""
    for value in vector.tolist():
        if not -math.inf < value < math.inf:  # NaN compares False
            return False
    return True


def all_true(mask: np.ndarray) -> bool:
    """mask.all() for the controller's hot path: the method's Python wrapper costs ~2 us a
    call, count_nonzero ~0.8 us, and a cycle makes eight such tests."""
    return np.count_nonzero(mask) == mask.size


def _rank(m: np.ndarray) -> int:
    return int(np.linalg.matrix_rank(m, tol=1e-9 * max(1.0, np.abs(m).max())))


def _check_tracking(A: np.ndarray, B: np.ndarray, C: np.ndarray, H: np.ndarray) -> None:
    """(A, B) controllable and (17) solvable for any (h2, h4); raises DesignError saying which fails."""
    n = A.shape[0]
    ctrb = np.hstack([np.linalg.matrix_power(A, i) @ B for i in range(n)])
    if _rank(ctrb) < n:
        raise DesignError("model: (A, B) is not controllable at the operating point (check gamma_a, gamma_b)")
    target = np.block([[A - np.eye(n), B], [H @ C, np.zeros((2, 2))]])
    if _rank(target) < n + 2:
        raise DesignError(
            "model: the target equations (17) are singular: h2 and h4 cannot be set independently "
            "(gamma_a + gamma_b = 1?)"
        )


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
    C = np.eye(4)
    H = C[list(CONTROLLED), :]
    _check_tracking(A, B, C, H)
    kind = config.observer.disturbance_model
    Bdist, Cdist = disturbance_matrices(config.observer, B)
    observed = observed_levels(Bdist.shape[1])
    failed = [c for c in offset_free_conditions(A, C, Bdist, Cdist, observed) if not c.passed]
    if failed:
        raise DesignError(f"observer.disturbance_model = {kind!r}: {failed[0].message}")

    return LinearModel(
        period_s=config.controller.period_s,
        operating_levels_m=h0,
        operating_flows_m3s=q0,
        Ac=Ac,
        Bc=Bc,
        A=A,
        B=B,
        Bd=Bdist,
        Cd=Cdist,
        disturbance_model=kind,
        observed=observed if observed is not None else (0, 1, 2, 3),
        C=C,
        H=H,
        x_min=(lim.level_min_m - h0) * LEVEL_SCALE,
        x_max=(lim.level_max_m - h0) * LEVEL_SCALE,
        u_min=(lim.flow_min_m3s - q0) * FLOW_SCALE,
        u_max=(lim.flow_max_m3s - q0) * FLOW_SCALE,
    )


def check_design(model: LinearModel) -> None:
    """build_linear_model's checks on a model whose split ratios changed (an adoption): (A, B)
    controllable, (17) solvable, the offset-free conditions. Raises DesignError saying which fails."""
    _check_tracking(model.A, model.B, model.C, model.H)
    failed = [c for c in offset_free_conditions(model.A, model.C, model.Bd, model.Cd, model.observed) if not c.passed]
    if failed:
        raise DesignError(failed[0].message)


TAYLOR_TERMS = 14  # with ||M|| <= 1/2 after scaling, the series' remainder is below 1e-16 relative


def zero_order_hold(A: np.ndarray, B: np.ndarray, period_s: float) -> tuple[np.ndarray, np.ndarray]:
    """physics.discretise (the exact ZOH, exp([[A, B], [0, 0]] T)) in numpy alone, for a rebuild between cycles.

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
    ``model``'s own (C, H, C_d, and B_d except for the input model, whose B_d is the new B). The checks of build_linear_model are not repeated: controllability
    and the target equations (17) depend on the split ratios, not on where the model is linearised.
    Raises DesignError where eq. (9) has no linearisation: a steady state without h1 > h2 > 0 and
    h3 > h4 > 0, which a pump at 0 flow gives (limits.flow_min_m3s may be 0).
    """
    q0 = np.minimum(np.maximum(np.asarray(flows_m3s, dtype=float), limits.flow_min_m3s), limits.flow_max_m3s)
    h0 = steady_state_levels(q0, tanks)
    try:
        Ac, Bc = linearise(h0, tanks)
    except ValueError as e:
        raise DesignError(f"no linear model at {np.round(q0 * 1e6, 3).tolist()} ml/s: {e}") from None
    A, B_si = zero_order_hold(Ac, Bc, model.period_s)
    B = B_si * (LEVEL_SCALE / FLOW_SCALE)
    # An input disturbance enters where the flows do (B_d = B), so it moves with the model; the state,
    # output and mixed models' B_d and C_d are the configuration's and stay.
    Bd = B.copy() if model.disturbance_model == "input" else model.Bd
    return replace(
        model, operating_levels_m=h0, operating_flows_m3s=q0, Ac=Ac, Bc=Bc, A=A, B=B, Bd=Bd,
        x_min=(limits.level_min_m - h0) * LEVEL_SCALE, x_max=(limits.level_max_m - h0) * LEVEL_SCALE,
        u_min=(limits.flow_min_m3s - q0) * FLOW_SCALE, u_max=(limits.flow_max_m3s - q0) * FLOW_SCALE,
    )


def disturbance_matrices(observer, B: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """B_d and C_d (scaled: d in mm, or in ml/s for input disturbances) of the configured disturbance model."""
    kind = observer.disturbance_model
    if kind == "input":  # a flow added to each pump's: d in ml/s
        return B.copy(), np.zeros((4, 2))
    if kind == "output":  # a bias on each measured level: d in mm
        return np.zeros((4, 4)), np.eye(4)
    Bd = np.eye(4) if observer.disturbance_matrix is None else np.array(observer.disturbance_matrix, dtype=float)
    if kind == "state":
        return Bd, np.zeros_like(Bd)
    return Bd, np.array(observer.output_disturbance_matrix, dtype=float)


def observed_levels(n_d: int) -> tuple[int, ...] | None:
    """The levels the observer corrects with: p = n_d outputs (offset-free needs n_d = p).

    With four disturbances, all four levels; with two (the input model), h2 and h4, so that the
    two disturbances make those two innovations zero at steady state. Otherwise None: no p fits.
    """
    return {4: (0, 1, 2, 3), 2: CONTROLLED}.get(n_d)


@dataclass(frozen=True)
class Condition:
    """One offset-free condition, whether it holds, and what its failure means."""
    name: str  # the condition, as the literature writes it
    passed: bool
    message: str  # when it fails: what that means, in one line


def offset_free_conditions(A: np.ndarray, C: np.ndarray, Bd: np.ndarray, Cd: np.ndarray,
                           observed: tuple[int, ...] | None) -> list[Condition]:
    """The conditions of Pannocchia & Rawlings (2003) and Maeder, Borrelli & Morari (2009), in order.

    With x+ = A x + B u + B_d d, d+ = d, y = C x + C_d d, measured y_m = C_m x + C_md d (p outputs):
    (A, C_m) detectable; the augmented model detectable, i.e. rank [[A - I, B_d], [C_m, C_md]] = n + n_d
    (Lemma 1 of P&R; this needs n_d <= p); and, for offset-free tracking, n_d = p, so that the
    observer's steady state makes every innovation zero (P&R Corollary, MBM Theorem 4).
    """
    n, nd = A.shape[0], Bd.shape[1]
    rows = list(observed) if observed is not None else list(range(C.shape[0]))
    Cm, Cmd = C[rows], Cd[rows]
    unstable = [lam for lam in np.linalg.eigvals(A) if abs(lam) >= 1.0 - 1e-12]
    detectable = all(_rank(np.vstack([A - lam * np.eye(n), Cm])) == n for lam in unstable)
    hautus = np.block([[A - np.eye(n), Bd], [Cm, Cmd]])
    rank = _rank(hautus)
    return [
        Condition("(A, C) detectable", detectable,
                  "(A, C) is not detectable: no observer can be stable"),
        Condition("n_d <= p", nd <= C.shape[0],
                  f"n_d = {nd} disturbances, more than the p = {C.shape[0]} measured levels: the augmented model "
                  "cannot be detectable (Pannocchia & Rawlings 2003, Lemma 1)"),
        Condition("rank [[A - I, B_d], [C, C_d]] = n + n_d", rank == n + nd,
                  f"rank [[A - I, B_d], [C, C_d]] = {rank} < n + n_d = {n + nd}: the augmented model (13) is "
                  "not detectable, the disturbances cannot be told from the states (Proposition 1)"),
        Condition("n_d = p", observed is not None and len(observed) == nd,
                  f"n_d = {nd}: offset-free tracking needs n_d = p, four disturbances for the four levels "
                  "or two for h2 and h4 (Proposition 3; Maeder, Borrelli & Morari 2009)"),
    ]
