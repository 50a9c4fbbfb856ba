"""State and disturbance observer (14)-(15) on the augmented model (13).

Filter form (ERRATA.md: legitimate and usually better): the measurement of
cycle k corrects the prediction before the move of cycle k is computed.

    prior      z-(k)  = Aa z+(k-1) + Ba u(k-1)
    correction z+(k)  = z-(k) + M (y(k) - Ca z-(k))

The prior error evolves as e(k+1) = Aa (I - M Ca) e(k) = (Aa - L Ca) e(k)
with L = Aa M, the predictor gain of (15). Its poles are checked at build.

The augmented model carries the configured disturbance model (model.py):
x+ = A x + B u + B_d d, y = C x + C_d d. The observer corrects with the
levels ``model.observed`` (p = n_d of them: all four, or h2 and h4 for the
two input disturbances), so that at steady state every innovation is zero.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from qtsd.config import ObserverSection
from qtsd.errors import DesignError
from qtsd.control.model import LEVEL_SCALE, LinearModel, all_true, mat_vec
from qtsd.control.riccati import scipy_dare


@dataclass(frozen=True)
class ObserverDesign:
    """The augmented model (13) and the observer's filter gain, fixed at design."""
    Aa: np.ndarray
    Ba: np.ndarray
    Ca: np.ndarray
    M: np.ndarray  # filter gain, (n + nd) x p
    poles: np.ndarray  # eigenvalues of Aa - L Ca
    observed: tuple[int, ...] = (0, 1, 2, 3)  # the levels Ca measures (p = len)


def augmented(model: LinearModel):
    """(Aa, Ba, Ca) of the augmented model (13): the state and the disturbances, Ca on the observed levels."""
    n, nd = 4, model.n_disturbances
    Aa = np.block([[model.A, model.Bd], [np.zeros((nd, n)), np.eye(nd)]])
    Ba = np.vstack([model.B, np.zeros((nd, model.B.shape[1]))])
    rows = list(model.observed)
    Ca = np.hstack([model.C[rows], model.Cd[rows]])
    return Aa, Ba, Ca


def disturbance_covariance(model: LinearModel, qd: float) -> np.ndarray:
    """The Kalman random walk of d: ``disturbance_noise_std_m`` is per tank's state and period.

    The input and output models get the same noise as it would show in their own d at steady state,
    with G = (I - A)^-1 the states' steady state per unit state disturbance: an output disturbance
    moves the levels by C G d, and the input disturbance closest to it in least squares is (G B)^+ G d.
    Measured on Table II, noise-free: with qd on the output disturbances directly the estimate is
    about ten times slower than the state model's (-2.5 mm after 500 s); with B^+ for the input model
    the loop leaves the level limits by 20 mm on the gamma 0.35/0.30 plant.
    """
    nd = model.n_disturbances
    if model.disturbance_model == "input":
        # least squares: the input disturbance whose steady state is closest to the state disturbance's
        G = np.linalg.inv(np.eye(4) - model.A)
        T = np.linalg.pinv(G @ model.B) @ G
    elif model.disturbance_model == "output":
        T = model.C @ np.linalg.inv(np.eye(4) - model.A)
    else:
        return qd * np.eye(nd)
    return qd * T @ T.T


def kalman_noise(cfg: ObserverSection, model: LinearModel) -> tuple[np.ndarray, np.ndarray]:
    """The Kalman design's process and measurement noise covariances, in the internal unit (mm per cycle)."""
    qx = (cfg.process_noise_std_m * LEVEL_SCALE) ** 2
    qd = (cfg.disturbance_noise_std_m * LEVEL_SCALE) ** 2
    nd, p = model.n_disturbances, len(model.observed)
    Qn = np.zeros((4 + nd, 4 + nd))
    Qn[:4, :4] = qx * np.eye(4)
    Qn[4:, 4:] = disturbance_covariance(model, qd)
    Rn = np.eye(p) * (cfg.measurement_noise_std_m * LEVEL_SCALE) ** 2
    return Qn, Rn


def design_observer(model: LinearModel, cfg: ObserverSection, riccati_P: np.ndarray | None = None) -> ObserverDesign:
    """``riccati_P``: the Kalman design's Riccati solution of (Aa', Ca', kalman_noise) when the caller has
    solved it (the successive linearisation, qtsd.control.riccati); None: solved here."""
    Aa, Ba, Ca = augmented(model)
    if cfg.design == "kalman":
        Qn, Rn = kalman_noise(cfg, model)
        try:
            P = scipy_dare(Aa.T, Ca.T, Qn, Rn) if riccati_P is None else riccati_P
        except (np.linalg.LinAlgError, ValueError) as e:
            raise DesignError(f"observer: the Kalman design has no stabilising solution ({e})") from None
        M = P @ Ca.T @ np.linalg.inv(Ca @ P @ Ca.T + Rn)
    else:
        from scipy.signal import place_poles  # imported here: scipy.signal takes ~0.3 s to import

        poles = np.array(cfg.poles, dtype=float)
        if np.any(np.abs(poles) >= 1):
            raise DesignError(f"observer.poles = {cfg.poles}: every pole must lie inside the unit circle")
        try:
            L = place_poles(Aa.T, Ca.T, poles).gain_matrix.T
        except ValueError as e:
            raise DesignError(f"observer.poles = {cfg.poles}: cannot be placed ({e})") from None
        M = np.linalg.solve(Aa, L)
    poles = np.linalg.eigvals(Aa - Aa @ M @ Ca)
    radius = float(np.max(np.abs(poles)))
    if radius >= 1.0 - 1e-9:
        raise DesignError(f"observer: unstable, largest pole modulus {radius:.6f} >= 1")
    Ld = (Aa @ M)[4:, :]
    if np.linalg.matrix_rank(Ld) < Ld.shape[0]:
        raise DesignError("observer: L_d has no full row rank (Proposition 2), the design cannot be offset-free")
    return ObserverDesign(Aa=Aa, Ba=Ba, Ca=Ca, M=M, poles=poles, observed=tuple(model.observed))


class Observer:
    """Holds z = [x_hat; d_hat] (scaled). No I/O, no clock."""

    def __init__(self, design: ObserverDesign):
        self.design = design
        self.z: np.ndarray | None = None
        # the four products of a step, as ``@`` computes them (model.mat_vec)
        self._Aa, self._Ba, self._Ca, self._M = (mat_vec(design.Aa), mat_vec(design.Ba), mat_vec(design.Ca),
                                                 mat_vec(design.M))
        self._observed = list(design.observed) if len(design.observed) < 4 else None

    def reset(self, x_measured: np.ndarray) -> None:
        """Start from the measurement (zero disturbance) so the first move does not kick."""
        n_aug = self.design.Aa.shape[0]
        self.z = np.zeros(n_aug)
        self.z[:4] = np.where(np.isfinite(x_measured), x_measured, 0.0)

    def update(self, x_measured: np.ndarray, valid: np.ndarray | None, u_applied: np.ndarray | None,
               restart_x: np.ndarray | None = None) -> np.ndarray:
        """Predict with the input applied last period, then correct with the valid channels.

        A channel that is not valid (failed sensor) contributes no innovation:
        its state runs on the model until the sensor is back. ``valid`` None: every
        channel is. ``restart_x``: per
        state, the value its prediction is replaced by before the correction (NaN:
        kept): a channel trusted again after a loss restarts its tank from the
        measurement, so its innovation is zero and does not move the disturbance
        estimate or the other states.
        """
        if self.z is None:
            self.reset(x_measured)
            prior = self.z
        else:
            prior = self._Aa(self.z) + self._Ba(u_applied)
            if restart_x is not None:
                prior[:4] = np.where(np.isfinite(restart_x), restart_x, prior[:4])
        observed = self._observed
        if observed is not None:
            x_measured = x_measured[observed]
            if valid is not None:
                valid = valid[observed]
        innovation = x_measured - self._Ca(prior)
        if valid is not None and not all_true(valid):
            innovation = np.where(valid, innovation, 0.0)
        self.z = prior + self._M(innovation)
        return self.z

    def coast(self, u_applied: np.ndarray) -> None:
        """A cycle with no measurement (DAQ read failed): predict only, so no period is lost."""
        if self.z is not None:
            self.z = self._Aa(self.z) + self._Ba(u_applied)

    @property
    def x_hat(self) -> np.ndarray:
        """The state estimate (scaled)."""
        return self._estimate()[:4]

    @property
    def d_hat(self) -> np.ndarray:
        """The disturbance estimate (scaled)."""
        return self._estimate()[4:]

    def _estimate(self) -> np.ndarray:
        if self.z is None:
            raise ValueError("the observer has no estimate before its first measurement")
        return self.z
