"""Error-state EKF baseline (15 states, `STATE_ORDER`) on filterpy.

filterpy's `KalmanFilter` holds the error-state covariance and does the covariance
prediction (`predict(F, Q)`) and the Joseph-form update (`update(z, R, H)`); the error state
itself is kept at zero between steps: the residual z - h(nominal) is passed as `z`, the
resulting correction is injected into the nominal state (`NominalState.inject`) and reset.
The nominal state is propagated by the shared strapdown mechanization, so the EKF and the
GTSAM estimator integrate the IMU the same way and read the same `ImuNoise`.

Outlier handling matches GTSAM's: the engine's chi-square gate, then the robust kernel as
an IRLS reweighting of R by the kernel weight at the whitened innovation norm.
"""

from __future__ import annotations

import numpy as np
from filterpy.kalman import KalmanFilter

from nav.estimators.base import EstimatorConfig
from nav.estimators.fusion import Backend, FusionEstimator
from nav.estimators.initialization import InitialState
from nav.estimators.measurements import Checked, Innovation
from nav.estimators.strapdown import Mechanization, NominalState, orthonormalize

_REORTHONORMALIZE_EVERY = 2000


class EkfBackend(Backend):
    def __init__(self, init: InitialState, cfg: EstimatorConfig, mech: Mechanization) -> None:
        self.cfg = cfg
        self.mech = mech
        self.t = init.t
        self.s = init.state.copy()
        self.kf = KalmanFilter(dim_x=15, dim_z=1)
        self.kf.x = np.zeros((15, 1))
        self.kf.P = init.cov.copy()
        self.version = 0
        self._steps = 0

    def propagate(self, t_end: float, f: np.ndarray, w: np.ndarray) -> None:
        dt = t_end - self.t
        if dt <= 0:
            return
        big_f, q = self.mech.transition(self.s, f - self.s.ba, dt, self.cfg.imu)
        self.mech.step(self.s, f, w, dt)
        self.kf.predict(F=big_f, Q=q)
        self.t = t_end
        self._steps += 1
        if self._steps % _REORTHONORMALIZE_EVERY == 0:
            self.s.c_nb = orthonormalize(self.s.c_nb)

    def prediction(self) -> tuple[NominalState, np.ndarray]:
        return self.s.copy(), self.kf.P.copy()

    def fork(self) -> EkfBackend:
        other = EkfBackend.__new__(EkfBackend)
        other.cfg, other.mech, other.t, other.s = self.cfg, self.mech, self.t, self.s.copy()
        other.kf = KalmanFilter(dim_x=15, dim_z=1)
        other.kf.x = np.zeros((15, 1))
        other.kf.P = self.kf.P.copy()
        other.version, other._steps = self.version, self._steps
        return other

    def fuse(self, m: Checked, inn: Innovation) -> None:
        weight = self.cfg.gate.weight(np.sqrt(inn.nis))
        self.kf.update(inn.y.reshape(-1, 1), R=inn.r / weight, H=inn.h)
        self.s.inject(self.kf.x.ravel())
        self.kf.x[:] = 0.0
        self.kf.P = 0.5 * (self.kf.P + self.kf.P.T)
        self.version += 1


class EkfEstimator(FusionEstimator):
    """Error-state EKF behind the common estimator interface."""

    name = "ekf"

    def _make_backend(self, init: InitialState) -> EkfBackend:
        return EkfBackend(init, self.cfg, self.mech)
