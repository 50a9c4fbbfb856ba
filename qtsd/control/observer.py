"""State and disturbance observer (14)-(15) on the augmented model (13).

Filter form (ERRATA.md: legitimate and usually better): the measurement of
cycle k corrects the prediction before the move of cycle k is computed.

    prior      z-(k)  = Aa z+(k-1) + Ba u(k-1)
    correction z+(k)  = z-(k) + M (y(k) - Ca z-(k))

The prior error evolves as e(k+1) = Aa (I - M Ca) e(k) = (Aa - L Ca) e(k)
with L = Aa M, the predictor gain of (15). Its poles are checked at build.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import solve_discrete_are

from qtsd.config import ObserverSection
from qtsd.errors import DesignError
from qtsd.control.model import LEVEL_SCALE, LinearModel, all_true


@dataclass(frozen=True)
class ObserverDesign:
    Aa: np.ndarray
    Ba: np.ndarray
    Ca: np.ndarray
    M: np.ndarray  # filter gain, (n + nd) x p
    poles: np.ndarray  # eigenvalues of Aa - L Ca


def augmented(model: LinearModel):
    n, nd = 4, model.n_disturbances
    Aa = np.block([[model.A, model.Bd], [np.zeros((nd, n)), np.eye(nd)]])
    Ba = np.vstack([model.B, np.zeros((nd, model.B.shape[1]))])
    Ca = np.hstack([model.C, np.zeros((model.C.shape[0], nd))])
    return Aa, Ba, Ca


def kalman_noise(cfg: ObserverSection, n_aug: int, p: int) -> tuple[np.ndarray, np.ndarray]:
    """The Kalman design's process and measurement noise covariances, in the internal unit (mm per cycle)."""
    qx = (cfg.process_noise_std_m * LEVEL_SCALE) ** 2
    qd = (cfg.disturbance_noise_std_m * LEVEL_SCALE) ** 2
    Qn = np.diag([qx] * 4 + [qd] * (n_aug - 4))
    Rn = np.eye(p) * (cfg.measurement_noise_std_m * LEVEL_SCALE) ** 2
    return Qn, Rn


def design_observer(model: LinearModel, cfg: ObserverSection, riccati_P: np.ndarray | None = None) -> ObserverDesign:
    """``riccati_P``: the Kalman design's Riccati solution of (Aa', Ca', kalman_noise) when the caller has
    solved it (the successive linearisation, qtsd.control.riccati); None: solved here."""
    Aa, Ba, Ca = augmented(model)
    n_aug, p = Aa.shape[0], Ca.shape[0]
    if cfg.design == "kalman":
        Qn, Rn = kalman_noise(cfg, n_aug, p)
        try:
            P = solve_discrete_are(Aa.T, Ca.T, Qn, Rn) if riccati_P is None else riccati_P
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
    return ObserverDesign(Aa=Aa, Ba=Ba, Ca=Ca, M=M, poles=poles)


class Observer:
    """Holds z = [x_hat; d_hat] (scaled). No I/O, no clock."""

    def __init__(self, design: ObserverDesign):
        self.design = design
        self.z: np.ndarray | None = None

    def reset(self, x_measured: np.ndarray) -> None:
        """Start from the measurement (zero disturbance) so the first move does not kick."""
        n_aug = self.design.Aa.shape[0]
        self.z = np.zeros(n_aug)
        self.z[:4] = np.where(np.isfinite(x_measured), x_measured, 0.0)

    def update(self, x_measured: np.ndarray, valid: np.ndarray, u_applied: np.ndarray | None) -> np.ndarray:
        """Predict with the input applied last period, then correct with the valid channels.

        A channel that is not valid (failed sensor) contributes no innovation:
        its state runs on the model until the sensor is back.
        """
        d = self.design
        if self.z is None:
            self.reset(x_measured)
            prior = self.z
        else:
            prior = d.Aa @ self.z + d.Ba @ u_applied
        innovation = x_measured - d.Ca @ prior
        if not all_true(valid):
            innovation = np.where(valid, innovation, 0.0)
        self.z = prior + d.M @ innovation
        return self.z

    def coast(self, u_applied: np.ndarray) -> None:
        """A cycle with no measurement (DAQ read failed): predict only, so no period is lost."""
        if self.z is not None:
            self.z = self.design.Aa @ self.z + self.design.Ba @ u_applied

    @property
    def x_hat(self) -> np.ndarray:
        return self.z[:4]

    @property
    def d_hat(self) -> np.ndarray:
        return self.z[4:]
