"""The controller: measured levels and a setpoint in, pump flows out, with all it computed.

One object per configured controller (offset-free MPC or the paper's LQR),
both with ``step(levels_m, setpoint_m, applied_flows_m3s=None)``. No I/O, no
clock: the loop times it and decides what reaches the pumps.

``applied_flows_m3s`` is what really reached the pumps during the period that
ends now (the safety layer or an operator may have overridden the last
command); the observer must predict with that, not with what it asked for.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import solve_discrete_are

from qtsd.config import Config
from qtsd.errors import DesignError
from qtsd.runtime.record import step_record
from qtsd.control.model import CONTROLLED, FLOW_SCALE, LEVEL_SCALE, LinearModel, all_true, build_linear_model
from qtsd.control.mpc import MpcQp, MpcWeights
from qtsd.control.observer import Observer, design_observer
from qtsd.control.target import TargetCalculator


@dataclass(frozen=True)
class StepResult:
    flows_m3s: np.ndarray  # the 2 pump flows this cycle asks for, always within the flow limits
    estimate_m: np.ndarray  # estimated levels h1..h4 (C x_hat + C_d d_hat)
    disturbance_m: np.ndarray  # B_d d_hat, metres per period entering each tank's state equation
    target_levels_m: np.ndarray
    target_flows_m3s: np.ndarray
    target_clipped: bool
    # PIQP's status name; "UNCONSTRAINED" when no limit was active and the unconstrained optimum,
    # which is then the QP's solution, was used without calling PIQP (mpc.py); "not_used" for the LQR
    qp_status: str
    qp_iterations: int = 0
    qp_solve_s: float = 0.0
    # Only the Nc free moves of the plan (control_horizon x 2), clipped to the flow limits; the
    # QP holds the input at the last of them to the end of the prediction horizon, so the
    # remaining N - Nc rows would repeat it. Empty for the LQR, which plans nothing.
    planned_flows_m3s: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    fallback: str | None = None  # why the flows did not come from this cycle's QP
    # Per tank, the worst violation of its level limits (lower or upper) the plan accepts over the
    # horizon: the QP's soft-limit slacks. NaN: no plan (the LQR, a failed solve).
    level_slack_m: np.ndarray = field(default_factory=lambda: np.full(4, np.nan))
    # C_d d_hat, metres on each measured level (zero but for the output and mixed disturbance models)
    output_disturbance_m: np.ndarray = field(default_factory=lambda: np.zeros(4))
    # The controller's own demand for this cycle before the clamp to the flow limits (flows_m3s is
    # the clamped one): the LQR's can leave the limits (the paper's Fig. 8(b)), the MPC's only in a fallback.
    demand_flows_m3s: np.ndarray = field(default_factory=lambda: np.full(2, np.nan))

    def record(self) -> dict:
        """This step's part of the /qtsd/cycle record (the fields and their names: qtsd.runtime.record)."""
        return step_record(self)


def weights_from_config(config: Config) -> MpcWeights:
    c = config.controller
    q = (1.0 / (np.array(c.level_error_scale_m) * LEVEL_SCALE)) ** 2
    r = (1.0 / (c.flow_scale_m3s * FLOW_SCALE)) ** 2
    s = (1.0 / (c.flow_change_scale_m3s * FLOW_SCALE)) ** 2
    return MpcWeights(
        Q=np.diag(q), R=r * np.eye(2), S=s * np.eye(2),
        slack_linear=c.level_limit_penalty_per_m / LEVEL_SCALE,
    )


def _measurement(model: LinearModel, levels_m):
    """Scaled measurement and which channels hold a number (a NaN or inf level stays non-finite)."""
    x = model.x_from_levels(levels_m)
    return x, np.isfinite(x)


def _clip(u: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    # np.clip's Python wrapper costs ~4 us on a 2-vector; this is the same for finite bounds.
    return np.minimum(np.maximum(u, lo), hi)


class SetpointHold:
    """A non-finite setpoint never reaches the target: hold the last finite one (at first, h0's)."""

    def __init__(self, model: LinearModel):
        self._initial_m = model.operating_levels_m[list(CONTROLLED)]
        self._last_m: np.ndarray | None = None

    def reset(self) -> None:
        self._last_m = None

    def __call__(self, setpoint_m) -> tuple[np.ndarray, str | None]:
        """The setpoint to use and, when the given one was not finite, a note saying what was held."""
        sp = np.array(setpoint_m, dtype=float)
        if all_true(np.isfinite(sp)):
            self._last_m = sp
            return sp, None
        held = self._last_m if self._last_m is not None else self._initial_m
        return held, f"setpoint {sp.tolist()} is not finite: held {held.tolist()} m"


class OffsetFreeMpc:
    """Observer (14) -> target (17) -> QP (19)-(20), per Section III's algorithm."""

    kind = "mpc"

    def __init__(self, config: Config, model: LinearModel | None = None):
        self.config = config
        self.model = model or build_linear_model(config)
        self.weights = weights_from_config(config)
        self.observer_design = design_observer(self.model, config.observer)
        self.observer = Observer(self.observer_design)
        self.targets = TargetCalculator(self.model, np.diag(self.weights.Q)[list(CONTROLLED)])
        c = config.controller
        self.qp = MpcQp(self.model, c.horizon, c.control_horizon, self.weights, c.solver_max_iter)
        self._u_last: np.ndarray | None = None  # what this controller last asked for (scaled)
        self._plan: np.ndarray | None = None  # absolute planned inputs (scaled) of the last good solve
        self._plan_age = 0
        self._setpoint = SetpointHold(self.model)

    def reset(self) -> None:
        self.observer.z = None
        self.targets.reset()
        self.qp.reset()
        self._u_last = None
        self._plan = None
        self._plan_age = 0
        self._setpoint.reset()

    def resume_from(self, estimate_m, disturbance_m, flows_m3s, setpoint_m, output_disturbance_m=None) -> None:
        """Stand where the controller that logged a cycle stood after it (a replay of part of a log):
        its estimate and disturbance estimate, the flows it asked for, and its setpoint."""
        self.reset()
        m = self.model
        # The record holds B_d d and C_d d; [B_d; C_d] has full column rank (the rank condition), so d is exact.
        effect = np.concatenate([np.asarray(disturbance_m, dtype=float),
                                 np.zeros(4) if output_disturbance_m is None else np.asarray(output_disturbance_m, dtype=float)])
        d = np.linalg.lstsq(np.vstack([m.Bd, m.Cd]), effect * LEVEL_SCALE, rcond=None)[0]
        self.observer.z = np.concatenate([m.x_from_levels(estimate_m) - m.Cd @ d, d])
        self._u_last = m.u_from_flows(flows_m3s)
        self._setpoint(setpoint_m)

    def _previous_input(self, applied_flows_m3s) -> np.ndarray:
        if applied_flows_m3s is not None:
            u = self.model.u_from_flows(applied_flows_m3s)
            if all_true(np.isfinite(u)):
                return u
        if self._u_last is not None:
            return self._u_last
        return np.zeros(2)  # first cycle: the operating point

    def coast(self, applied_flows_m3s=None) -> None:
        """No measurement this cycle: carry the estimate one period on the model."""
        self.observer.coast(self._previous_input(applied_flows_m3s))

    def step(self, levels_m, setpoint_m, applied_flows_m3s=None) -> StepResult:
        m = self.model
        y, valid = _measurement(m, levels_m)
        setpoint, setpoint_note = self._setpoint(setpoint_m)
        u_prev = self._previous_input(applied_flows_m3s)
        z = self.observer.update(y, valid, u_prev)
        x_hat, d_hat = z[:4], z[4:]
        target = self.targets.compute(d_hat, m.r_from_setpoint(setpoint))
        y_bias = m.Cd @ d_hat  # an output disturbance: the levels are C x + C_d d, and so are their limits
        # (the QP uses its x_target argument only for the level limits)
        sol = self.qp.solve(x_hat - target.x, target.x + y_bias, target.u, u_prev)
        fallback = None
        if sol.solved:
            plan = sol.du + target.u
            self._plan, self._plan_age = plan, 0
        elif self._plan is not None and self._plan_age + 1 < len(self._plan):
            # A failed solve never reaches the pumps: continue the last good plan.
            self._plan_age += 1
            plan = self._plan[self._plan_age:]
            fallback = f"qp {sol.status}: shifted plan of {self._plan_age} cycle(s) ago"
        else:
            plan = target.u.reshape(1, 2)
            fallback = f"qp {sol.status}: target input"
        # This cycle's move is the first of the (clipped) moves the log shows.
        demand = plan[0]
        moves = _clip(plan[:self.qp.Nc], m.u_min, m.u_max)
        planned_flows = m.flows_from_u(moves)
        self._u_last = moves[0]
        if setpoint_note:
            fallback = setpoint_note if fallback is None else f"{setpoint_note}; {fallback}"
        return StepResult(
            flows_m3s=planned_flows[0],
            estimate_m=m.levels_from_x(x_hat + y_bias),
            disturbance_m=m.Bd @ d_hat / LEVEL_SCALE,
            output_disturbance_m=y_bias / LEVEL_SCALE,
            demand_flows_m3s=m.flows_from_u(demand),
            target_levels_m=m.levels_from_x(target.x + y_bias),
            target_flows_m3s=m.flows_from_u(target.u),
            target_clipped=target.clipped,
            qp_status=sol.status,
            qp_iterations=sol.iterations,
            qp_solve_s=sol.solve_time_s,
            planned_flows_m3s=planned_flows,
            fallback=fallback,
            level_slack_m=np.full(4, np.nan) if sol.slack is None else np.maximum(sol.slack[:4], sol.slack[4:]) / LEVEL_SCALE,
        )


class SaturatedLqr:
    """The paper's comparison: state feedback to the nominal target, no disturbance model.

    u = u_bar - K (y - x_bar) with (x_bar, u_bar) from (17) with d = 0, saturated
    at the pump limits. All four levels are measured, so no observer; a failed
    channel is taken to sit at its target (no feedback from it).
    """

    kind = "lqr"

    def __init__(self, config: Config, model: LinearModel | None = None):
        self.config = config
        self.model = model or build_linear_model(config)
        self.weights = weights_from_config(config)
        m, w = self.model, self.weights
        P = solve_discrete_are(m.A, m.B, w.Q, w.R)
        self.K = np.linalg.solve(w.R + m.B.T @ P @ m.B, m.B.T @ P @ m.A)
        self.targets = TargetCalculator(m, np.diag(w.Q)[list(CONTROLLED)])
        self._zero_d = np.zeros(m.n_disturbances)
        self._setpoint = SetpointHold(m)

    def reset(self) -> None:
        self._setpoint.reset()
        self.targets.reset()

    def resume_from(self, estimate_m, disturbance_m, flows_m3s, setpoint_m, output_disturbance_m=None) -> None:
        """The LQR has no state but the setpoint it holds."""
        self.reset()
        self._setpoint(setpoint_m)

    def coast(self, applied_flows_m3s=None) -> None:
        pass  # no state

    def step(self, levels_m, setpoint_m, applied_flows_m3s=None) -> StepResult:
        m = self.model
        y, valid = _measurement(m, levels_m)
        setpoint, setpoint_note = self._setpoint(setpoint_m)
        x_bar, u_bar = self.targets.exact(self._zero_d, m.r_from_setpoint(setpoint))
        x = np.where(valid, y, x_bar)
        demand = u_bar - self.K @ (x - x_bar)  # the paper's LQR: its demand may leave the flow limits
        u = _clip(demand, m.u_min, m.u_max)  # the pumps get the clamped flows
        return StepResult(
            flows_m3s=m.flows_from_u(u),
            demand_flows_m3s=m.flows_from_u(demand),
            estimate_m=m.levels_from_x(x),
            disturbance_m=np.zeros(4),
            target_levels_m=m.levels_from_x(x_bar),
            target_flows_m3s=m.flows_from_u(u_bar),
            target_clipped=False,
            qp_status="not_used",
            fallback=setpoint_note,
        )


def build_controller(config: Config, kind: str | None = None):
    """The configured controller (or ``kind`` = "mpc" / "lqr"); raises DesignError."""
    kind = kind or config.controller.kind
    if kind not in ("mpc", "lqr"):  # e.g. a log's metadata naming something that is no controller
        raise DesignError(f"controller {kind!r}: no such controller (mpc or lqr)")
    return OffsetFreeMpc(config) if kind == "mpc" else SaturatedLqr(config)
