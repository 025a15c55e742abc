"""Error-state EKF baseline (15 states, `STATE_ORDER`, plus the barometer bias) on filterpy.

filterpy's `KalmanFilter` holds the error-state covariance and does the covariance
prediction (`predict(F, Q)`) and the Joseph-form update (`update(z, R, H)`); the error state
itself is kept at zero between steps: the residual z - h(nominal) is passed as `z`, the
resulting correction is injected into the nominal state (`NominalState.inject`) and reset.
The nominal state is propagated by the shared strapdown mechanization, so the EKF and the
GTSAM estimator integrate the IMU the same way and read the same `ImuNoise`.

The barometer bias and the compass bias (random walks, EstimatorConfig.baro_bias_* and
heading_bias_*) are the 16th and 17th error states, kept inside the filter; `prediction`
reports the 15x15 STATE_ORDER block.

Outlier handling matches GTSAM's: the engine's chi-square gate, then the robust kernel as
an IRLS reweighting of R by the kernel weight at the whitened innovation norm.
"""

from __future__ import annotations

import numpy as np
from filterpy.kalman import KalmanFilter

from orthonav.nav.estimators.base import EstimatorConfig
from orthonav.nav.estimators.fusion import Backend, FusionEstimator
from orthonav.nav.estimators.initialization import InitialState
from orthonav.nav.estimators.measurements import BARO_BIAS, N_AUGMENTED, Checked, Innovation, innovation
from orthonav.nav.estimators.strapdown import Mechanization, NominalState, orthonormalize

_REORTHONORMALIZE_EVERY = 2000
_N = N_AUGMENTED  # error states: STATE_ORDER + the barometer and compass biases
_BIASES = slice(BARO_BIAS, N_AUGMENTED)


class EkfBackend(Backend):
    def __init__(self, init: InitialState, cfg: EstimatorConfig, mech: Mechanization) -> None:
        self.cfg = cfg
        self.mech = mech
        self.t = init.t
        self.s = init.state.copy()
        self.b, sigmas = init.bias_prior(cfg)  # (barometer m, compass rad)
        self.kf = KalmanFilter(dim_x=_N, dim_z=1)
        self.kf.x = np.zeros((_N, 1))
        self.kf.P = np.zeros((_N, _N))
        self.kf.P[:BARO_BIAS, :BARO_BIAS] = init.cov
        self.kf.P[_BIASES, _BIASES] = np.diag(sigmas**2)
        self._walk = np.array([cfg.baro_bias_random_walk, cfg.heading_bias_random_walk]) ** 2
        self.version = 0
        self._steps = 0

    def propagate(self, t_end: float, f: np.ndarray, w: np.ndarray) -> None:
        dt = t_end - self.t
        if dt <= 0:
            return
        big_f, q = np.eye(_N), np.zeros((_N, _N))
        big_f[:BARO_BIAS, :BARO_BIAS], q[:BARO_BIAS, :BARO_BIAS] = self.mech.transition(self.s, f - self.s.ba, dt,
                                                                                      self.cfg.imu)
        q[_BIASES, _BIASES] = np.diag(self._walk * dt)
        self.mech.step(self.s, f, w, dt)
        self.kf.predict(F=big_f, Q=q)
        self.t = t_end
        self._steps += 1
        if self._steps % _REORTHONORMALIZE_EVERY == 0:
            self.s.c_nb = orthonormalize(self.s.c_nb)

    def prediction(self) -> tuple[NominalState, np.ndarray]:
        return self.s.copy(), self.kf.P[:BARO_BIAS, :BARO_BIAS].copy()

    def prediction_augmented(self) -> tuple[NominalState, np.ndarray]:
        return self.s.copy(), self.kf.P.copy()

    def innovation(self, m: Checked) -> Innovation:
        return innovation(m, self.s, self.kf.P, self.b)

    def sensor_biases(self) -> tuple[np.ndarray, np.ndarray]:
        return self.b.copy(), np.sqrt(np.diag(self.kf.P)[_BIASES])

    def fork(self) -> EkfBackend:
        other = EkfBackend.__new__(EkfBackend)
        other.cfg, other.mech, other.t, other.s, other.b = self.cfg, self.mech, self.t, self.s.copy(), self.b.copy()
        other._walk = self._walk
        other.kf = KalmanFilter(dim_x=_N, dim_z=1)
        other.kf.x = np.zeros((_N, 1))
        other.kf.P = self.kf.P.copy()
        other.version, other._steps = self.version, self._steps
        return other

    def fuse(self, m: Checked, inn: Innovation) -> None:
        weight = self.cfg.gate.weight(np.sqrt(inn.nis))
        self.kf.update(inn.y.reshape(-1, 1), R=inn.r / weight, H=inn.h)
        dx = self.kf.x.ravel()
        self.s.inject(dx[:BARO_BIAS])
        self.b += dx[_BIASES]
        self.kf.x[:] = 0.0
        self.kf.P = 0.5 * (self.kf.P + self.kf.P.T)
        self.version += 1


class EkfEstimator(FusionEstimator):
    """Error-state EKF behind the common estimator interface."""

    name = "ekf"

    def _make_backend(self, init: InitialState) -> EkfBackend:
        return EkfBackend(init, self.cfg, self.mech)
