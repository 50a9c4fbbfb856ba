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

from qtsd.config import Config
from qtsd.errors import DesignError
from qtsd.record import step_record
from qtsd.control.adaptation import Advice, SplitEstimator, advise
from qtsd.control.model import (CONTROLLED, FLOW_SCALE, LEVEL_SCALE, LinearModel, all_finite, build_linear_model,
                                 check_design, frozen_made, linear_model_at, plain_defaults)
from qtsd.control.mpc import UNCONSTRAINED, MpcQp, MpcWeights
from qtsd.control.observer import Observer, augmented, design_observer, kalman_noise
from qtsd.control.riccati import scipy_dare, solve_dare
from qtsd.control.target import TargetCalculator
from qtsd.plant.physics import flows_for_setpoint, steady_state_levels


@dataclass(frozen=True)
class StepResult:
    """One step's outputs: the flows asked for and everything computed on the way (the cycle record's part)."""
    flows_m3s: np.ndarray  # the 2 pump flows this cycle asks for, always within the flow limits
    estimate_m: np.ndarray  # estimated levels h1..h4 (C x_hat + C_d d_hat)
    disturbance_m: np.ndarray  # B_d d_hat, metres per period entering each tank's state equation
    target_levels_m: np.ndarray
    target_flows_m3s: np.ndarray
    target_clipped: bool
    # PIQP's status name; "UNCONSTRAINED" when no limit was active and the unconstrained optimum,
    # which is then the QP's solution, was used without calling PIQP (mpc.py); "not_used" for the LQR
    qp_status: str
    qp_iterations: int = 0  # PIQP's, summed over its solves this step (how many: qp.last.piqp_solves)
    qp_solve_s: float = 0.0
    # Only the Nc free moves of the plan (control_horizon x 2), clipped to the flow limits; the
    # QP holds the input at the last of them to the end of the prediction horizon, so the
    # remaining N - Nc rows would repeat it. Empty for the LQR, which plans nothing.
    planned_flows_m3s: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    # why the flows did not come from this cycle's QP, and notes on what the controller held or kept
    # instead of what it was given or meant to do (a non-finite setpoint, a failed re-linearisation)
    fallback: str | None = None
    # Per tank, the worst violation of its level limits (lower or upper) the plan accepts over the
    # horizon: the QP's soft-limit slacks. NaN: no plan (the LQR, a failed solve).
    level_slack_m: np.ndarray = field(default_factory=lambda: np.full(4, np.nan))
    # The controlled outputs ("h2", "h4") whose steady-state target is not their setpoint: the
    # limits made them give way (target_clipped); () when the target is the setpoint.
    target_gave_way: tuple[str, ...] = ()
    # Where the model that computed this step is linearised (model.linearisation): the pump flows of
    # its operating point (the levels follow from eq. (5)); NaN for the LQR, which has no such record.
    operating_flows_m3s: np.ndarray = field(default_factory=lambda: np.full(2, np.nan))
    # This step is the first on a model re-linearised (at operating_flows_m3s) since the step before.
    relinearised: bool = False
    # C_d d_hat, metres on each measured level (zero but for the output and mixed disturbance models)
    output_disturbance_m: np.ndarray = field(default_factory=lambda: np.zeros(4))
    # The controller's own demand for this cycle before the clamp to the flow limits (flows_m3s is
    # the clamped one): the LQR's can leave the limits (the paper's Fig. 8(b)), the MPC's only in a fallback.
    demand_flows_m3s: np.ndarray = field(default_factory=lambda: np.full(2, np.nan))
    # model.adaptation (qtsd/control/adaptation.py; NaN or None: off, or nothing yet): the standing
    # estimate of (gamma_a, gamma_b) and its 95 % half-widths, the last fit's excitation per pump (m of
    # one tank), the advice's verdict, and the advice's sentence on the step where it changed.
    # None with adaptation off: no array is built on a step that has no estimate (the record leaves them out).
    split_estimate: np.ndarray | None = None
    split_half_width: np.ndarray | None = None
    split_excitation_m: np.ndarray | None = None
    adaptation_advice: str | None = None
    adaptation_changed: str | None = None
    # the split ratios of the model that computed this step (None: adaptation off, or the LQR)
    model_gamma: np.ndarray | None = None
    # the standing estimate of the outlets (a2, a4), its 95 % half-widths, and the model's, m^2
    outlet_estimate_m2: np.ndarray | None = None
    outlet_half_width_m2: np.ndarray | None = None
    model_outlets_m2: np.ndarray | None = None
    # the operator froze automatic adoption (qtsd ctl model freeze, or revert with adopt); None: adaptation off
    adaptation_frozen: bool | None = None

    # This step's part of the /qtsd/cycle record (the fields and their names: qtsd.record), r.record().
    record = step_record


_STEP_DEFAULTS = plain_defaults(StepResult)  # the split's fields: None with adaptation off


def weights_from_config(config: Config) -> MpcWeights:
    """The configuration's scales as the MPC's weights in internal units (1 / scale^2)."""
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
        self._given: tuple | None = None  # the tuple _last_m was made from (a tuple cannot change)

    def reset(self) -> None:
        """Forget the last finite setpoint: h0's is held again until a finite one comes."""
        self._last_m = self._given = None

    def __call__(self, setpoint_m) -> tuple[np.ndarray, str | None]:
        """The setpoint to use and, when the given one was not finite, a note saying what was held.
        The very tuple of the last call again (the operator's, most cycles): its array again."""
        if setpoint_m is self._given:
            return self._last_m, None  # type: ignore[return-value]  # set with _given
        sp = np.array(setpoint_m, dtype=float)
        self._given = None
        if all_finite(sp):
            self._last_m = sp
            if type(setpoint_m) is tuple:
                self._given = setpoint_m
            return sp, None
        held = self._last_m if self._last_m is not None else self._initial_m
        return held, f"setpoint {sp.tolist()} is not finite: held {held.tolist()} m"


CACHED_OPERATING_POINTS = 16  # models kept for a return to an operating point (a few hundred kB each)
CACHE_MATCH = 0.2  # a kept model within this fraction of relinearise_threshold_m of the new point serves


class OffsetFreeMpc:
    """Observer (14) -> target (17) -> QP (19)-(20), per Section III's algorithm.

    With ``model.linearisation = "target"``, successive linearisation: when the steady state of
    the model at the target's flows lies more than ``model.relinearise_threshold_m`` (any tank)
    from the operating point, the model is re-linearised there and the observer gain, the
    terminal weight, the QP and the target calculation are rebuilt. That work waits until the
    cycle's outputs are written: the runner calls ``between_cycles()`` then, and the next step
    runs on the new model. A step that finds it not done (a replay, a bench, a caller that
    only steps) does it first, so the flows are the same whoever runs it. Riccati equations
    are solved by doubling (riccati.py). The last CACHED_OPERATING_POINTS designs are kept: a
    return to one only swaps it in. The switch is bumpless: the estimate, the flows and the
    plan move to the new deviation coordinates unchanged in absolute terms, and the disturbance
    estimate takes up the difference between the two models' one-step predictions, so the
    next prior is the one the old model would have made.
    """

    kind = "mpc"

    def __init__(self, config: Config, model: LinearModel | None = None, design: tuple | None = None):
        """``design``: the ``design`` of a controller built before on an equal configuration, whose run is
        over (a campaign's worker keeps one per configuration, qtsd.campaign.worker): taken as built
        (MpcQp.as_built, TargetCalculator.reset) instead of designed again; the model, the observer
        design and every matrix of the QP and the target are only read by a run."""
        self.config = config
        self.weights = weights_from_config(config)
        self._priority = tuple(config.controller.target_priority)
        self._tanks = config.model.tanks()
        self._successive = config.model.linearisation == "target"
        self._threshold_m = config.model.relinearise_threshold_m
        self._frame = None if design is None else design[2].frame  # the QP's model-free parts, for every rebuild
        if design is None:
            self._initial = self._parts(model or build_linear_model(config))
        else:
            design[2].as_built()
            design[3].reset()
            self._initial = design
        self.design = self._initial  # (model, observer design, QP, target) as built, whatever the run switches to
        self._use(*self._initial)
        # Operating points built before, most recent last: a setpoint that returns switches at once.
        self._cache = {tuple(self.model.operating_flows_m3s): self._initial}
        self.observer = Observer(self.observer_design)
        # The last step's target levels (successive linearisation): the check between cycles is owed.
        self._owed_target_m: np.ndarray | None = None
        self._relinearised = False  # the model was switched since the last step
        # between_cycles ran since the last step and nothing it reads changed since, so the step need not run
        # it again (the QP's prepare of the same active set would find its map kept). False after a step,
        # another QP (_use), a reset, a log to follow.
        self._prepared = False
        self._failed_levels_m: np.ndarray | None = None  # where the last re-linearisation failed
        self._note: str | None = None  # a failed re-linearisation, for the next step's record
        self._u_last: np.ndarray | None = None  # what this controller last asked for (scaled)
        self._plan: np.ndarray | None = None  # absolute planned inputs (scaled) of the last good solve
        self._plan_age = 0
        self._setpoint = SetpointHold(self.model)
        self._r_of: tuple = (None, None, None)  # (setpoint array, model, its r of (17)) of the last step
        # model.adaptation: the online split estimate, fed every step; its samples' times are the
        # steps' count times the period (the controller has no clock).
        self._split = (SplitEstimator(self._tanks, config.controller.period_s, outlets=True)
                       if config.model.adaptation != "off" else None)
        self._split_samples = 0
        self._advice: Advice | None = None  # the advice last announced
        self._adopting = config.model.adaptation == "adopt"
        self._owed_adoption: Advice | None = None  # an adoption the check between cycles owes
        self._last_adoption_t_s = -np.inf
        self._owed_fit_t_s: float | None = None  # the time of the sample that made a fit due
        self._adaptation_notes: list[str] = []  # adoptions and changes of advice, for the next step's record

    @property
    def kept_operating_points(self) -> int:
        """How many designs (operating points) are kept for a return, the one in use included."""
        return len(self._cache)

    def _parts(self, model: LinearModel, fast: bool = False):
        """The model and everything designed on it. ``fast``: the Riccati equations by doubling
        (riccati.py), a tenth of scipy's time, for a rebuild between two cycles."""
        c, cfg, w = self.config.controller, self.config.observer, self.weights
        observer_P = terminal_P = None
        if fast:
            if cfg.design == "kalman":
                Aa, _, Ca = augmented(model)
                observer_P = solve_dare(Aa.T, Ca.T, *kalman_noise(cfg, model))
            terminal_P = solve_dare(model.A, model.B, w.Q, w.R)
        qp = MpcQp(model, c.horizon, c.control_horizon, w, c.solver_max_iter, terminal_P, frame=self._frame)
        self._frame = qp.frame  # the same at every operating point: built with the first design only
        return (model, design_observer(model, cfg, riccati_P=observer_P), qp,
                TargetCalculator(model, np.diag(w.Q)[list(CONTROLLED)], self._priority))

    def _use(self, model, design, qp, targets) -> None:
        self.model, self.observer_design, self.qp, self.targets = model, design, qp, targets
        self._prepared = False  # another QP: its prepare is owed

    def _parts_at(self, flows_m3s, levels_m):
        """The design at ``flows_m3s`` (the steady state ``levels_m``). An operating point built before
        and within CACHE_MATCH of the threshold of it (every tank) is taken instead."""
        near = self._threshold_m * CACHE_MATCH
        key = next((k for k, parts in self._cache.items()
                    if np.max(np.abs(parts[0].operating_levels_m - levels_m)) <= near), None)
        if key is None:
            model = linear_model_at(self.model, self._tanks, self.config.limits, flows_m3s)
            parts = self._parts(model, fast=True)
            key = tuple(model.operating_flows_m3s)
        else:
            parts = self._cache.pop(key)
            parts[2].reset()  # fresh solvers, as when built: PIQP's last bits depend on what it solved before
            parts[3].reset()
        self._cache[key] = parts  # the most recent last
        while len(self._cache) > CACHED_OPERATING_POINTS:
            del self._cache[next(iter(self._cache))]
        return parts

    def _new_operating_point(self, target_levels_m: np.ndarray):
        """(flows, levels) to re-linearise at for this target, or None while the model serves.

        The new operating point is the model's own steady state at the target's h2 and h4 (the
        inverse of eq. (5)), flows clipped to the limits: there the re-linearised model's target
        is its operating point, so one rebuild follows a setpoint step, not a chase of the
        linear model's extrapolated target flows."""
        h2, h4 = target_levels_m[list(CONTROLLED)]
        if not (np.isfinite(h2) and np.isfinite(h4)):
            return None
        flows, levels = flows_for_setpoint(max(h2, 0.0), max(h4, 0.0), self._tanks)
        lim = self.config.limits
        clipped = np.minimum(np.maximum(flows, lim.flow_min_m3s), lim.flow_max_m3s)
        if np.any(clipped != flows):
            levels = steady_state_levels(clipped, self._tanks)
        if not np.max(np.abs(levels - self.model.operating_levels_m)) > self._threshold_m:
            return None
        failed = self._failed_levels_m
        if failed is not None and np.max(np.abs(levels - failed)) <= self._threshold_m * CACHE_MATCH:
            return None  # not tried again until the target moves away from where it failed
        return clipped, levels

    def between_cycles(self) -> bool:
        """The work that can wait until the cycle's outputs are written; True when it switched models.

        With ``model.linearisation = "target"``: the last step's target against the operating
        point and, beyond the threshold, the design at the new point (2.4-4.0 ms median on the 2-core
        VM at load 4-9, 2026-12-21; a kept point 0.35-0.59 ms: docs/model.md) and the bumpless switch
        to it. The runner calls it after each cycle; step() and coast() call it first when it has not run since
        the last step, so it runs once whoever calls it.
        Last, the QP keeps its last active set's solution as a map of the next cycle's inputs (MpcQp.prepare)."""
        # nothing owed (most cycles): what _owed_work would find, without its two calls
        nothing_owed = self._split is None and self._owed_adoption is None and self._owed_target_m is None
        switched = False if nothing_owed else self._owed_work()
        self.qp.prepare()
        self._prepared = True
        return switched

    def _catch_up(self) -> None:
        """A step's (or a coast's) first: between_cycles if the runner did not run it since the last step or
        something it reads changed since (a replay, a bench, a caller that only steps); then it is owed again."""
        if not self._prepared:
            self.between_cycles()
        self._prepared = False

    def _owed_work(self) -> bool:
        """between_cycles' adaptation and re-linearisation; True when it switched models."""
        if self._split is not None:
            self._fit_owed()
        switched = self._adopt_owed()
        target_m, self._owed_target_m = self._owed_target_m, None
        if target_m is None:
            return switched
        point = self._new_operating_point(target_m)
        if point is None:
            return switched
        try:
            # _switch raises (a non-finite estimate in its least squares) before it changes anything
            self._switch(*self._parts_at(*point))
        except (np.linalg.LinAlgError, DesignError) as e:  # no design there: the model in use stays
            self._failed_levels_m = point[1]
            self._note = (f"re-linearisation at {np.round(point[0] * 1e6, 3).tolist()} ml/s failed ({e}); "
                          f"the model stays linearised at {np.round(self.model.operating_flows_m3s * 1e6, 3).tolist()} ml/s")
            return switched
        self._relinearised = True
        return True

    def _adopt_owed(self) -> bool:
        """The owed adoption, if any (model.adaptation = "adopt", or the operator's adopt and revert). The
        model takes the advice's split and outlets a2, a4 (the estimate's, or the configured ones on a revert)
        at its own operating point, through the bumpless switch of the re-linearisation; the designs kept for
        other operating points are the old model's and go; the model a reset returns to takes them too.
        True when it switched."""
        advice, self._owed_adoption = self._owed_adoption, None
        if advice is None:
            return False
        old = self._tanks
        tanks = old.with_changes(**advice.tank_changes(old))
        lim = self.config.limits
        try:
            model = linear_model_at(self.model, tanks, lim, self.model.operating_flows_m3s)
            check_design(model)
            parts = self._parts(model, fast=True)
            initial = self._initial
            if np.any(initial[0].operating_flows_m3s != model.operating_flows_m3s):
                home = linear_model_at(initial[0], tanks, lim, initial[0].operating_flows_m3s)
                initial = self._parts(home, fast=True)
            else:
                initial = parts
            self._switch(*parts)
        except (np.linalg.LinAlgError, DesignError) as e:  # no design with that split: the model in use stays
            self._adaptation_notes.append(f"adoption of gamma_a {advice.gamma_a:.3f}, gamma_b {advice.gamma_b:.3f} failed "
                                   f"({e}): the model keeps gamma_a {old.gamma_a:.3f}, gamma_b {old.gamma_b:.3f}")
            return False
        self._tanks, self._initial = tanks, initial
        self._cache = {tuple(model.operating_flows_m3s): parts}
        self._failed_levels_m = None
        self._relinearised = True
        self._adaptation_notes.append(advice.adopted(old))
        standing = self._split.standing if self._split is not None else None
        self._announce(advise(tanks.gamma_a, tanks.gamma_b, standing, tanks.outlet_areas_m2))  # against the new model
        return True

    def _switch(self, model: LinearModel, design, qp, targets) -> None:
        """Bumpless transfer to ``model``: the absolute estimate, flows and plan stay what they were."""
        old = self.model
        shift_x = (old.operating_levels_m - model.operating_levels_m) * LEVEL_SCALE
        shift_u = (old.operating_flows_m3s - model.operating_flows_m3s) * FLOW_SCALE
        z = self.observer.z
        if z is not None:
            x, d = z[:4], z[4:]
            u = self._u_last if self._u_last is not None else np.zeros(2)
            predicted = old.A @ x + old.B @ u + old.Bd @ d + shift_x  # the old model's prior, new coordinates
            x_new, u_new = x + shift_x, u + shift_u
            # d moves only as far as B_d lets it explain the difference: a disturbance B_d does not
            # reach (an output disturbance, if a model has one) keeps its value.
            gap = predicted - (model.A @ x_new + model.B @ u_new + model.Bd @ d)
            d_new = d + np.linalg.lstsq(model.Bd, gap, rcond=None)[0]
            self.observer = Observer(design)
            self.observer.z = np.concatenate([x_new, d_new])
        else:
            self.observer = Observer(design)
        if self._u_last is not None:
            self._u_last = self._u_last + shift_u
        if self._plan is not None:
            self._plan = self._plan + shift_u
        qp.continue_from(self.qp)
        targets.continue_from(self.targets)
        self._use(model, design, qp, targets)

    def reset(self) -> None:
        """Start again as at start: from the next measurement, on the model linearised where configured."""
        if self.model is not self._initial[0]:
            self._use(*self._initial)
            self.observer = Observer(self.observer_design)
        self._owed_target_m = None
        self._relinearised = False
        self._failed_levels_m = self._note = None
        self._prepared = False
        self.observer.z = None
        self.targets.reset()
        self.qp.reset()
        self._u_last = None
        self._plan = None
        self._plan_age = 0
        self._setpoint.reset()
        if self._split is not None:  # a new window; the standing estimate is the plant's, and stays
            self._split.restart()
            self._owed_fit_t_s = None  # the window it was owed on is gone

    def resume_from(self, estimate_m, disturbance_m, flows_m3s, setpoint_m, operating_flows_m3s=None,
                    output_disturbance_m=None, target_levels_m=None, model_gamma=None, model_outlets_m2=None,
                    adaptation_frozen=None) -> None:
        """Stand where the controller that logged a cycle stood after it (a replay of part of a log):
        its estimate and disturbance estimate, the flows it asked for, and its setpoint; with a
        successive linearisation, also the operating point its model had (the record's
        ``operating_flows_m3s``; None: the configured one) and its target (``target_levels_m``),
        which the check between cycles compares with that point; with model.adaptation, the split and
        outlets (a2, a4) of its model (``model_gamma``, ``model_outlets_m2``; None: the model's stay) and
        whether the operator had frozen adoption (``adaptation_frozen``). The estimator's window is not
        in a record: it starts empty."""
        if self._split is not None and model_gamma is not None:
            notes = len(self._adaptation_notes)
            self._owed_adoption = _logged_model(model_gamma, model_outlets_m2)
            self._adopt_owed()  # the switch as an adoption makes it; the state is the record's below
            del self._adaptation_notes[notes:]  # no adoption to announce: the model was the log's already
        if self._split is not None and adaptation_frozen is not None:
            self._frozen = bool(adaptation_frozen)
            self._adopting = self.config.model.adaptation == "adopt" and not self._frozen and not self._following
        self.reset()
        if self._successive and operating_flows_m3s is not None and np.all(np.isfinite(operating_flows_m3s)):
            self._use(*self._parts(linear_model_at(self.model, self._tanks, self.config.limits,
                                                   operating_flows_m3s), fast=True))
            self.observer = Observer(self.observer_design)
        m = self.model
        # The record holds B_d d and C_d d; [B_d; C_d] has full column rank (the rank condition), so d is exact.
        effect = np.concatenate([np.asarray(disturbance_m, dtype=float),
                                 np.zeros(4) if output_disturbance_m is None else np.asarray(output_disturbance_m, dtype=float)])
        d = np.linalg.lstsq(np.vstack([m.Bd, m.Cd]), effect * LEVEL_SCALE, rcond=None)[0]
        self.observer.z = np.concatenate([m.x_from_levels(estimate_m) - m.Cd @ d, d])
        self._u_last = m.u_from_flows(flows_m3s)
        self._setpoint(setpoint_m)
        if self._successive and target_levels_m is not None:
            # the record's target is C x + C_d d; the check is on the state's target C x
            self._owed_target_m = np.asarray(target_levels_m, dtype=float) - m.Cd @ d / LEVEL_SCALE

    def coast(self, applied_flows_m3s=None) -> None:
        """No measurement this cycle: carry the estimate one period on the model."""
        self._catch_up()
        self.observer.coast(self._previous_input(applied_flows_m3s))
        if self._split is not None:  # no measurement: the balance breaks, a new window
            self._split_samples += 1
            self._split.restart()

    def _previous_input(self, applied_flows_m3s) -> np.ndarray:
        if applied_flows_m3s is not None:
            u, finite = self.model.applied_u(applied_flows_m3s)
            if finite or all_finite(u):
                return u
        if self._u_last is not None:
            return self._u_last
        return np.zeros(2)  # first cycle: the operating point

    def _plan_after(self, sol, target_u: np.ndarray) -> tuple[np.ndarray, str | None]:
        """The absolute planned inputs after this cycle's solve, and why they are not its plan if so."""
        if sol.solved:
            self._plan, self._plan_age = sol.du + target_u, 0
            return self._plan, None
        if self._plan is not None and self._plan_age + 1 < len(self._plan):
            # A failed solve never reaches the pumps: continue the last good plan.
            self._plan_age += 1
            return self._plan[self._plan_age:], f"qp {sol.status}: shifted plan of {self._plan_age} cycle(s) ago"
        return target_u.reshape(1, 2), f"qp {sol.status}: target input"

    def step(self, levels_m, setpoint_m, applied_flows_m3s=None, restart=None) -> StepResult:
        """``restart``: per tank, True when its channel is trusted again this cycle after a loss (the
        safety layer's RETURN_CHECK_CYCLES): its state restarts from the measurement, while the
        disturbance estimate and the other states are kept (a bumpless return; reset() would lose d)."""
        self._catch_up()
        m = self.model
        y, finite = m.measured_x(levels_m)
        # every channel holds a number (most cycles: the observer skips the mask); else which do
        valid = None if finite else np.isfinite(y)
        setpoint, setpoint_note = self._setpoint(setpoint_m)
        u_prev = self._previous_input(applied_flows_m3s)
        restart_x = None
        if restart is not None and any(restart) and self.observer.z is not None:
            # the levels are C x + C_d d: the state that gives the measured level with d as it stands
            x_measured = y - m.Cd_times(self.observer.z[4:])
            restart_x = np.where(np.asarray(restart, dtype=bool) & np.isfinite(y), x_measured, np.nan)
        z = self.observer.update(y, valid, u_prev, restart_x)
        x_hat, d_hat = z[:4], z[4:]
        if setpoint is not self._r_of[0] or m is not self._r_of[1]:  # the same array on the same model: its r
            self._r_of = (setpoint, m, m.r_from_setpoint(setpoint))
        target = self.targets.compute(d_hat, self._r_of[2])
        y_bias = m.Cd_times(d_hat)  # an output disturbance: the levels are C x + C_d d, and so are their limits
        target_y = target.x + y_bias  # (the QP uses its x_target argument only for the level limits)
        sol = self.qp.solve(x_hat - target.x, target_y, target.u, u_prev)
        plan, fallback = self._plan_after(sol, target.u)
        # This cycle's move is the first of the (clipped) moves the log shows.
        moves = _clip(plan[:self.qp.Nc], m.u_min, m.u_max)
        # A solved plan meets the flow bounds (the QP's exact solution sits on one to the last bit or
        # two: (u_min - u_target) + u_target): its demand is the clipped move; a fallback's is its own.
        demand = moves[0] if sol.solved else plan[0]
        # the moves, the demand and the target's flows in m^3/s by one conversion, the same per element as
        # flows_from_u (and the levels as levels_from_x): a third of the small numpy calls of the record
        flows = m.flows_from_u(np.concatenate([moves, demand[None], target.u[None]]))  # np.vstack: 11 Python calls
        planned_flows, nc = flows[:-2], len(moves)
        # the levels (as levels_from_x: h0 + x / LEVEL_SCALE) and the disturbances' effects in metres, by one
        # division: each element's the same as its own conversion's
        metres = np.concatenate([x_hat + y_bias, target_y, target.x, m.Bd_times(d_hat), y_bias]).reshape(5, 4) / LEVEL_SCALE
        levels = m.operating_levels_m + metres[:3]
        self._u_last = moves[0]
        notes = (setpoint_note, self._note, fallback)
        fallback = ("; ".join([n for n in notes if n]) or None) if any(notes) else None
        relinearised, self._relinearised, self._note = self._relinearised, False, None
        if self._successive:  # re-linearised where the plant's levels will be: the state's target (C_d d is on the sensors)
            self._owed_target_m = levels[2]
        values = {
            "flows_m3s": planned_flows[0], "estimate_m": levels[0], "disturbance_m": metres[3],
            "output_disturbance_m": metres[4], "demand_flows_m3s": flows[nc], "target_levels_m": levels[1],
            "target_flows_m3s": flows[nc + 1], "target_clipped": target.clipped, "target_gave_way": target.gave_way,
            "operating_flows_m3s": m.operating_flows_m3s, "relinearised": relinearised, "qp_status": sol.status,
            "qp_iterations": sol.iterations, "qp_solve_s": sol.solve_time_s, "planned_flows_m3s": planned_flows,
            "fallback": fallback,
            "level_slack_m": (np.full(4, np.nan) if sol.slack is None
                              # no limit active: its slacks are 0 (mpc.py), and max(0, 0) / 1e3 is 0
                              else np.zeros(4) if sol.status is UNCONSTRAINED
                              else np.maximum(sol.slack[:4], sol.slack[4:]) / LEVEL_SCALE),
        }
        if self._split is not None:
            values.update(self._adapt(levels_m, applied_flows_m3s))
        # every field given or plainly defaulted (the split's, None with adaptation off): StepResult(**values)
        return frozen_made(StepResult, _STEP_DEFAULTS, values)

    def _adapt(self, levels_m, applied_flows_m3s) -> dict:
        """model.adaptation: this step's sample to the split estimate (a fit it makes due waits until
        between_cycles), and the estimate's part of the record as it stands."""
        if self._split is None:
            return {}
        t_s = self._split_samples * self.config.controller.period_s
        self._split_samples += 1
        split = self._split
        self._owed_fit_t_s = t_s if split.sample(t_s, levels_m, applied_flows_m3s) else None
        if self._advice is None:  # the first step: the advice before any window
            self._announce(advise(self._tanks.gamma_a, self._tanks.gamma_b, None, self._tanks.outlet_areas_m2))
        standing, latest = split.standing, split.latest
        notes, self._adaptation_notes = self._adaptation_notes, []
        return dict(
            split_estimate=np.full(2, np.nan) if standing is None else np.array([standing.gamma_a, standing.gamma_b]),
            split_half_width=(np.full(2, np.nan) if standing is None
                              else np.array([standing.half_width_a, standing.half_width_b])),
            split_excitation_m=np.full(2, np.nan) if latest is None else np.array(latest.excitation_m),
            adaptation_advice=self._advice.verdict if self._advice is not None else None,
            adaptation_changed="; ".join(notes) or None,
            model_gamma=np.array([self._tanks.gamma_a, self._tanks.gamma_b]),
            outlet_estimate_m2=None if standing is None else _known_pair(standing.outlet_areas_m2),
            outlet_half_width_m2=None if standing is None else _known_pair(standing.outlet_half_widths_m2),
            model_outlets_m2=np.array(self._tanks.outlet_areas_m2)[[1, 3]],
            adaptation_frozen=self._frozen,
        )

    def _announce(self, advice: Advice) -> None:
        """The advice as it stands; its sentence for the next record (and event) when it changed."""
        if _advice_changed(self._advice, advice):
            self._adaptation_notes.append(advice.sentence)
        self._advice = advice

    def _fit_owed(self) -> None:
        """Between cycles: the window's fit the last step made due, the advice from it, and with
        "adopt" an adoption when the advice is to adopt and the adaptation period has passed."""
        t_s, self._owed_fit_t_s = self._owed_fit_t_s, None
        if t_s is None or self._split is None:
            return
        self._split.fit()
        advice = advise(self._tanks.gamma_a, self._tanks.gamma_b, self._split.standing, self._tanks.outlet_areas_m2)
        if (self._adopting and advice.verdict == "adopt"
                and t_s - self._last_adoption_t_s >= self.config.model.adaptation_period_s):
            # adopted at once: the adoption's sentence says it, then the advice against the new model
            self._advice, self._owed_adoption, self._last_adoption_t_s = advice, advice, t_s
        else:
            self._announce(advice)

    # -- the operator's hands on model.adaptation (qtsd ctl model; qtsd.runtime.operator) ---------------
    # Each raises ValueError with the refusal's sentence and changes nothing then. The model changes
    # through _adopt_owed, the automatic adoption's bumpless switch; freezing clears _adopting, the one
    # flag automatic adoption reads, so the estimator still fits and advises.
    _frozen = False  # the operator froze automatic adoption (qtsd ctl model freeze, or revert)
    _following = False  # a replay that resumed from a record: the model is the log's (follow_log)

    def adaptation_status(self) -> dict:
        """model.adaptation as it stands: the split and outlets (a2, a4) in use and the configured ones, frozen
        or not, the standing estimate, the advice, and how long until an automatic adoption may come again."""
        cfg, standing = self.config.model, self._adaptation_on("status").standing
        advice = advise(self._tanks.gamma_a, self._tanks.gamma_b, standing, self._tanks.outlet_areas_m2)
        left_s = self.config.model.adaptation_period_s - (self._sample_t_s() - self._last_adoption_t_s)
        outlets = widths = None  # not estimated (no estimate yet, or one without outlets)
        if standing is not None and standing.outlet_areas_m2 is not None:
            outlets, widths = standing.outlet_areas_m2, standing.outlet_half_widths_m2
        return {"adaptation": cfg.adaptation, "frozen": self._frozen,
                "model_gamma": [self._tanks.gamma_a, self._tanks.gamma_b],
                "configured_gamma": [cfg.gamma_a, cfg.gamma_b],
                "model_outlets_m2": list(_outlets(self._tanks.outlet_areas_m2)),
                "configured_outlets_m2": list(_outlets(cfg.outlet_areas_m2)),
                "estimate": None if standing is None else [standing.gamma_a, standing.gamma_b],
                "half_width": None if standing is None else [standing.half_width_a, standing.half_width_b],
                "outlet_estimate_m2": None if outlets is None else list(outlets),
                "outlet_half_width_m2": None if widths is None else list(widths),
                "advice": advice.verdict, "advice_sentence": advice.sentence,
                "period_left_s": max(0.0, left_s)}

    def freeze_adaptation(self, frozen: bool) -> str:
        """Freeze (True) or resume (False) automatic adoption; the model in use stays. The sentence."""
        self._adaptation_on("freeze" if frozen else "resume")
        if self.config.model.adaptation != "adopt":
            raise ValueError('model.adaptation is "advise": nothing is adopted automatically, so there is nothing '
                             f"to {'freeze' if frozen else 'resume'} (qtsd ctl model adopt adopts the estimate)")
        was, self._frozen = self._frozen, frozen
        self._adopting = not frozen and not self._following
        split = f"gamma_a {self._tanks.gamma_a:.3f}, gamma_b {self._tanks.gamma_b:.3f}"
        if was == frozen:
            return f"already {'frozen' if frozen else 'adopting'}: the model keeps {split}"
        if frozen:
            return f"frozen: the model keeps {split}; the estimator runs on and advises, nothing is adopted"
        return f"adopting again: the model ({split}) takes a confident estimate at most once per adaptation period"

    def adopt_now(self) -> tuple[tuple[float, float, float, float], Advice]:
        """The standing estimate adopted now, if it passes every rule automatic adoption checks but the
        period: confident, inside the bounds, away from the model, the gain's sign kept. Returns the old
        (gamma_a, gamma_b, a2, a4) and the advice adopted."""
        standing = self._adaptation_on("adopt").standing
        advice = advise(self._tanks.gamma_a, self._tanks.gamma_b, standing, self._tanks.outlet_areas_m2)
        if advice.verdict != "adopt":
            raise ValueError(f"model adopt refused: {advice.sentence}")
        return self._operator_switch(advice, "adopt", "adopted by the operator (qtsd ctl model adopt)")

    def revert_model(self) -> tuple[tuple[float, float, float, float], Advice]:
        """Back to the configured split and outlets, bumplessly; with "adopt", automatic adoption is frozen
        (else the next fit would adopt the same estimate again). Returns the old (gamma_a, gamma_b, a2, a4)
        and the configured ones."""
        self._adaptation_on("revert")
        cfg, tanks = self.config.model, self._tanks
        a2, a4 = _outlets(cfg.outlet_areas_m2)
        if ((tanks.gamma_a, tanks.gamma_b) == (cfg.gamma_a, cfg.gamma_b)
                and _outlets(tanks.outlet_areas_m2) == (a2, a4)):
            raise ValueError(f"model revert refused: nothing adopted, the model has the configured split "
                             f"gamma_a {cfg.gamma_a:.3f}, gamma_b {cfg.gamma_b:.3f} and outlets "
                             f"a2 {a2 * 1e6:.3f}, a4 {a4 * 1e6:.3f} mm^2")
        configured = Advice("adopt", "the configured model", cfg.gamma_a, cfg.gamma_b, np.nan, np.nan, (a2, a4))
        old = self._operator_switch(configured, "revert", "reverted by the operator (qtsd ctl model revert) to the configured "
                                                "split and outlets")
        if cfg.adaptation == "adopt":
            self._frozen, self._adopting = True, False
        return old

    def adopt_logged(self, gamma, outlets_m2, half_widths=(np.nan, np.nan), outlet_half_widths_m2=None):
        """The operator's adoption of the split ``gamma`` and outlets (a2, a4) a log says the daemon's
        controller made (a replay: its estimator's window may not be the daemon's), bumplessly, as adopt_now
        switches. Returns what adopt_now returns."""
        self._adaptation_on("adopt")
        advice = _logged_model(gamma, outlets_m2)
        advice = Advice("adopt", advice.sentence, advice.gamma_a, advice.gamma_b, *half_widths,
                        advice.outlet_areas_m2, outlet_half_widths_m2)
        return self._operator_switch(advice, "adopt", "adopted by the operator (qtsd ctl model adopt), as the log has it")

    def follow_log(self, model_gamma, model_outlets_m2) -> None:
        """A replay that resumed from a record, whose estimator has not the daemon's window (nor its fits'
        times): automatic adoption stops for good, and the model takes the log's split and outlets, through
        the adoption's switch between cycles, where they differ from the model's (None: the model's stay)."""
        if self._split is None:
            return
        self._following, self._adopting = True, False
        self._prepared = False
        if model_gamma is None:
            return
        logged = _logged_model(model_gamma, model_outlets_m2)
        tanks = self._tanks
        if (logged.gamma_a, logged.gamma_b) != (tanks.gamma_a, tanks.gamma_b) or (
                logged.outlet_areas_m2 is not None and logged.outlet_areas_m2 != _outlets(tanks.outlet_areas_m2)):
            self._owed_adoption = logged

    def _adaptation_on(self, action: str) -> SplitEstimator:
        """The estimator; ValueError for ``action`` when model.adaptation is off."""
        if self._split is None:
            raise ValueError(f'model {action} refused: model.adaptation is "off": nothing is estimated and the model '
                             'keeps the configured split (set model.adaptation = "advise" or "adopt" and restart)')
        return self._split

    def _sample_t_s(self) -> float:
        """The time of the last sample the estimator was given, on its own count of periods."""
        return (self._split_samples - 1) * self.config.controller.period_s

    def _operator_switch(self, advice: Advice, action: str, said: str):
        """The bumpless switch of an automatic adoption to ``advice``'s split and outlets; its note says who
        asked. The adaptation period starts again from it. Returns the old (gamma_a, gamma_b, a2, a4)."""
        old = (self._tanks.gamma_a, self._tanks.gamma_b, *_outlets(self._tanks.outlet_areas_m2))
        first = len(self._adaptation_notes)
        self._owed_adoption = advice
        switched = self._adopt_owed()
        note = self._adaptation_notes[first]  # _adopt_owed's first note: the adoption's, or why it failed
        if not switched:
            raise ValueError(f"model {action} failed: {note}")
        outlets = ("" if advice.outlet_areas_m2 is None else
                   ", a2 {:.3f} -> {:.3f}, a4 {:.3f} -> {:.3f} mm^2".format(
                       old[2] * 1e6, advice.outlet_areas_m2[0] * 1e6, old[3] * 1e6, advice.outlet_areas_m2[1] * 1e6))
        self._adaptation_notes[first] = (f"{said}: the model's gamma_a {old[0]:.3f} -> {advice.gamma_a:.3f}, "
                                         f"gamma_b {old[1]:.3f} -> {advice.gamma_b:.3f}{outlets}"
                                         + ("" if np.isnan(advice.half_width_a) else
                                            f" (+- {advice.half_width_a:.3f}, +- {advice.half_width_b:.3f}, 95 %)"))
        self._last_adoption_t_s = self._sample_t_s()
        return old, advice


def _outlets(areas_m2) -> tuple[float, float]:
    """(a2, a4), the outlets the estimator learns, of the four outlet areas a1..a4."""
    return float(areas_m2[1]), float(areas_m2[3])


def _logged_model(model_gamma, model_outlets_m2) -> Advice:
    """The split (gamma_a, gamma_b) and outlets (a2, a4; None: the model's) a log gives, as an adoption's advice
    without an interval."""
    outlets = None if model_outlets_m2 is None else (float(model_outlets_m2[0]), float(model_outlets_m2[1]))
    return Advice("adopt", "the log's model", float(model_gamma[0]), float(model_gamma[1]), np.nan, np.nan, outlets)


def _known_pair(values) -> np.ndarray | None:
    """An estimate's (a2, a4) as an array; None when not estimated."""
    return None if values is None else np.array(values)


def _advice_changed(before: Advice | None, now: Advice) -> bool:
    """Worth an event: another verdict, or an adoption proposed that moved beyond its own interval."""
    if before is None or before.verdict != now.verdict:
        return True
    return now.verdict == "adopt" and not (abs(now.gamma_a - before.gamma_a) <= now.half_width_a
                                           and abs(now.gamma_b - before.gamma_b) <= now.half_width_b)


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
        P = scipy_dare(m.A, m.B, w.Q, w.R)
        self.K = np.linalg.solve(w.R + m.B.T @ P @ m.B, m.B.T @ P @ m.A)
        self.targets = TargetCalculator(m, np.diag(w.Q)[list(CONTROLLED)])
        self._zero_d = np.zeros(m.n_disturbances)
        self._setpoint = SetpointHold(m)

    def reset(self) -> None:
        """Start again: forget the held setpoint; fresh target solvers."""
        self._setpoint.reset()
        self.targets.reset()

    def resume_from(self, estimate_m, disturbance_m, flows_m3s, setpoint_m, operating_flows_m3s=None,
                    output_disturbance_m=None, target_levels_m=None) -> None:
        """The LQR has no state but the setpoint it holds (and its model is never re-linearised)."""
        self.reset()
        self._setpoint(setpoint_m)

    def coast(self, applied_flows_m3s=None) -> None:
        """Nothing to carry on: the LQR has no state."""

    def between_cycles(self) -> bool:
        """False: nothing waits, its model is never re-linearised."""
        return False

    def step(self, levels_m, setpoint_m, applied_flows_m3s=None, restart=None) -> StepResult:
        """u = u_bar - K (y - x_bar), clamped to the pumps' limits; ``restart``: ignored (no estimate)."""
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


def build_controller(config: Config, kind: str | None = None, design: tuple | None = None):
    """The configured controller (or ``kind`` = "mpc" / "lqr"); raises DesignError. ``design``: an earlier
    MPC's ``design`` on an equal configuration, whose run is over (OffsetFreeMpc); the LQR designs anew."""
    kind = kind or config.controller.kind
    if kind not in ("mpc", "lqr"):  # e.g. a log's metadata naming something that is no controller
        raise DesignError(f"controller {kind!r}: no such controller (mpc or lqr)")
    return OffsetFreeMpc(config, design=design) if kind == "mpc" else SaturatedLqr(config)
