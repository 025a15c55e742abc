"""The default estimator: a GTSAM factor graph with IMU preintegration.

Keyframes (X pose, V velocity, B IMU bias, Z barometer bias, H compass bias) are linked by
CombinedImuFactor and, for Z and H, random-walk BetweenFactors (EstimatorConfig.baro_bias_*,
heading_bias_*); one is inserted at
the capture time of every accepted absolute fix (GPSFactor on the nav-frame position, its own
covariance, under the robust kernel; a GpsFix adds a velocity prior, a fix with a heading a
yaw factor on the pose) and at least every
`keyframe_interval_s`. Baro and heading samples are gated one by one against the IMU
prediction and enter at the next keyframe as one altitude / one compass factor (yaw + H): the
information-weighted mean innovation added to the keyframe's predicted value (each sample's
innovation is taken against the prediction at its own time, so the IMU carries it to the
keyframe; the transport error is the prediction error over < 1 s, far below baro noise).

The solver is iSAM2 with QR factorization (gtsam 4.3's Cholesky path rejects well-posed IMU
problems with small bias random walks; see shared/reference/packages.md), either on the whole
graph or inside an IncrementalFixedLagSmoother (bounded cost; the default). Covariances are
iSAM2 joint marginals of (X, V, B, Z, H), mapped from GTSAM's body-frame Pose3 tangent to the NED
STATE_ORDER (`gtsam_factors.cov_to_ned`). Between keyframes the state is `pim.predict` from
the last optimized keyframe and its covariance the keyframe marginal pushed through the
linearized CombinedImuFactor: P_j = A_j^-1 (A_i P_i A_i' + I) A_j^-T with the factor's
whitened Jacobians A_i (keyframe) and A_j (predicted state); the sensor biases are carried
along (`predict_augmented`) for gating baro and compass samples.
"""

from __future__ import annotations

import copy
import time
from dataclasses import dataclass, field

import gtsam
import numpy as np
from gtsam.symbol_shorthand import B, H, V, X, Z

from orthonav.nav.errors import EstimatorError
from orthonav.nav.estimators.base import EstimatorConfig
from orthonav.nav.estimators.fusion import Backend, FusionEstimator, Predictor
from orthonav.nav.estimators.gtsam_factors import (
    altitude_factor,
    cov_to_gtsam,
    cov_to_ned,
    heading_factor,
    nominal,
    preintegration_params,
    robust,
)
from orthonav.nav.estimators.initialization import InitialState
from orthonav.nav.estimators.measurements import BARO_BIAS, N_AUGMENTED, Checked, Innovation, innovation
from orthonav.nav.estimators.strapdown import NominalState, yaw_of
from orthonav.nav.validate import non_negative, positive

SMOOTHERS = ("fixed_lag", "isam2")
FACTORIZATIONS = ("QR", "CHOLESKY")
MIN_KEYFRAME_DT = 1e-3  # a fix closer than this to the last keyframe is attached to it
# Column blocks of a linearized CombinedImuFactor (keys X_i, V_i, X_j, V_j, B_i, B_j).
_COLS_I = np.r_[0:9, 18:24]
_COLS_J = np.r_[9:18, 24:30]


@dataclass(frozen=True)
class GtsamConfig:
    """Solver options. `lag_s` only applies to the fixed-lag smoother; `extra_updates` runs
    more iSAM2 iterations after each keyframe (helps after a large correction).

    Relinearization (None = by smoother): 0.01 / every update inside the fixed-lag window,
    which is bounded so eager relinearization is cheap; GTSAM's own 0.1 / every 10th update
    for the full iSAM2 graph, where eager relinearization costs O(graph) per update
    (see benchmarks/bench_fusion.py)."""

    smoother: str = "fixed_lag"
    lag_s: float = 10.0
    keyframe_interval_s: float = 1.0
    factorization: str = "QR"
    relinearize_threshold: float | None = None
    relinearize_skip: int | None = None
    extra_updates: int = 0
    integration_sigma: float = 1e-4

    def __post_init__(self) -> None:
        if self.smoother not in SMOOTHERS:
            raise EstimatorError(f"gtsam.smoother: expected one of {SMOOTHERS}, got {self.smoother!r}")
        if self.factorization not in FACTORIZATIONS:
            raise EstimatorError(f"gtsam.factorization: expected one of {FACTORIZATIONS}, got {self.factorization!r}")
        positive(self.lag_s, "gtsam.lag_s", EstimatorError)
        if positive(self.keyframe_interval_s, "gtsam.keyframe_interval_s", EstimatorError) < 10 * MIN_KEYFRAME_DT:
            raise EstimatorError(f"gtsam.keyframe_interval_s: expected >= {10 * MIN_KEYFRAME_DT}, "
                                 f"got {self.keyframe_interval_s}")
        eager = self.smoother == "fixed_lag"
        if self.relinearize_threshold is None:
            object.__setattr__(self, "relinearize_threshold", 0.01 if eager else 0.1)
        if self.relinearize_skip is None:
            object.__setattr__(self, "relinearize_skip", 1 if eager else 10)
        non_negative(self.relinearize_threshold, "gtsam.relinearize_threshold", EstimatorError)
        for name in ("relinearize_skip", "extra_updates"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < (1 if name == "relinearize_skip" else 0):
                raise EstimatorError(f"gtsam.{name}: expected a non-negative integer (skip >= 1), got {v!r}")
        positive(self.integration_sigma, "gtsam.integration_sigma", EstimatorError)


@dataclass
class Keyframe:
    index: int
    t: float
    pose: gtsam.Pose3
    vel: np.ndarray
    bias: gtsam.imuBias.ConstantBias
    cov: np.ndarray  # joint marginal of (X, V, B, Z, H) in GTSAM tangent order (17x17)
    sensor_biases: np.ndarray = field(default_factory=lambda: np.zeros(2))  # (barometer m, compass rad)
    _values: gtsam.Values | None = None

    def prediction_values(self) -> gtsam.Values:
        """Values with this keyframe as X0, V0, B0 and B1 (a fresh copy each call: inserting a
        ConstantBias costs ~35 us in the Python wrapper, copying a Values < 1 us)."""
        if self._values is None:
            self._values = gtsam.Values()
            self._values.insert(X(0), self.pose)
            self._values.insert(V(0), self.vel)
            self._values.insert(B(0), self.bias)
            self._values.insert(B(1), self.bias)
        return gtsam.Values(self._values)


def predict(kf: Keyframe, pim: gtsam.PreintegratedCombinedMeasurements) -> tuple[NominalState, np.ndarray]:
    """State and 15x15 NED covariance at the end of `pim`, from keyframe `kf`."""
    s, p = predict_augmented(kf, pim, np.zeros(2))
    return s, p[:BARO_BIAS, :BARO_BIAS]


def predict_augmented(kf: Keyframe, pim: gtsam.PreintegratedCombinedMeasurements,
                      random_walks: np.ndarray) -> tuple[NominalState, np.ndarray]:
    """State and 17x17 NED covariance (STATE_ORDER + barometer and compass biases) at the end
    of `pim`. The biases are random walks (`random_walks`: their densities), their
    cross-covariance carried by the IMU factor's linear map Phi = A_j^-1 A_i (they do not
    enter the IMU factor)."""
    n = BARO_BIAS
    if pim.deltaTij() <= 0.0:
        return nominal(kf.pose, kf.vel, kf.bias), cov_to_ned(kf.cov, kf.pose.rotation().matrix())
    nav = pim.predict(gtsam.NavState(kf.pose, kf.vel), kf.bias)
    factor = gtsam.CombinedImuFactor(X(0), V(0), X(1), V(1), B(0), B(1), pim)
    values = kf.prediction_values()
    values.insert(X(1), nav.pose())
    values.insert(V(1), nav.velocity())
    a, _ = factor.linearize(values).jacobian()
    a_i, a_j_inv = a[:, _COLS_I], np.linalg.inv(a[:, _COLS_J])
    phi = a_j_inv @ a_i
    p_j = np.empty((N_AUGMENTED, N_AUGMENTED))
    p_j[:n, :n] = a_j_inv @ (a_i @ kf.cov[:n, :n] @ a_i.T + np.eye(n)) @ a_j_inv.T
    p_j[:n, n:] = phi @ kf.cov[:n, n:]
    p_j[n:, :n] = p_j[:n, n:].T
    p_j[n:, n:] = kf.cov[n:, n:] + np.diag(np.asarray(random_walks, float) ** 2 * pim.deltaTij())
    return nominal(nav.pose(), nav.velocity(), kf.bias), cov_to_ned(p_j, nav.pose().rotation().matrix())


class GtsamHead(Predictor):
    """IMU look-ahead from a keyframe (a copy of the preintegration, never in the graph)."""

    def __init__(self, kf: Keyframe, pim: gtsam.PreintegratedCombinedMeasurements, t: float) -> None:
        self.kf, self.pim, self.t = kf, pim, t

    def propagate(self, t_end: float, f: np.ndarray, w: np.ndarray) -> None:
        if t_end > self.t:
            self.pim.integrateMeasurement(f, w, t_end - self.t)
            self.t = t_end

    def prediction(self) -> tuple[NominalState, np.ndarray]:
        return predict(self.kf, self.pim)

    def fork(self) -> GtsamHead:
        return GtsamHead(self.kf, copy.copy(self.pim), self.t)


class GtsamBackend(Backend):
    def __init__(self, init: InitialState, cfg: EstimatorConfig, gcfg: GtsamConfig) -> None:
        self.cfg, self.gcfg = cfg, gcfg
        self.params = preintegration_params(cfg, gcfg.integration_sigma)
        prm = gtsam.ISAM2Params()
        prm.setFactorization(gcfg.factorization)
        prm.relinearizeSkip = gcfg.relinearize_skip
        prm.setRelinearizeThreshold(gcfg.relinearize_threshold)
        if gcfg.smoother == "fixed_lag":
            self._fls = gtsam.IncrementalFixedLagSmoother(gcfg.lag_s, prm)
            self._isam = None
        else:
            self._fls, self._isam = None, gtsam.ISAM2(prm)
        self.version = 0
        self.update_seconds: list[float] = []  # wall time of each keyframe update (benchmarks)
        self._aux: dict[str, list[tuple[float, float, float]]] = {"baro": [], "heading": []}  # (y, r, t)
        self._walks = np.array([cfg.baro_bias_random_walk, cfg.heading_bias_random_walk])
        s = init.state
        pose = gtsam.Pose3(gtsam.Rot3(s.c_nb), s.p)
        bias = gtsam.imuBias.ConstantBias(s.ba, s.bg)
        cov = cov_to_gtsam(init.cov, s.c_nb)
        graph = gtsam.NonlinearFactorGraph()
        graph.add(gtsam.PriorFactorPose3(X(0), pose, gtsam.noiseModel.Gaussian.Covariance(cov[0:6, 0:6])))
        graph.add(gtsam.PriorFactorVector(V(0), s.v, gtsam.noiseModel.Gaussian.Covariance(cov[6:9, 6:9])))
        graph.add(gtsam.PriorFactorConstantBias(B(0), bias, gtsam.noiseModel.Gaussian.Covariance(cov[9:15, 9:15])))
        values = gtsam.Values()
        values.insert(X(0), pose)
        values.insert(V(0), s.v)
        values.insert(B(0), bias)
        means, sigmas = init.bias_prior(cfg)
        for key, mean, sigma in zip((Z(0), H(0)), means, sigmas):
            graph.add(gtsam.PriorFactorVector(key, np.array([mean]), gtsam.noiseModel.Isotropic.Sigma(1, float(sigma))))
            values.insert(key, np.array([mean]))
        self.t = init.t
        self._update(graph, values, 0, init.t)
        self._kf = self._read(0, init.t)
        self.pim = gtsam.PreintegratedCombinedMeasurements(self.params, self._kf.bias)

    # -- Predictor
    def propagate(self, t_end: float, f: np.ndarray, w: np.ndarray) -> None:
        if t_end <= self.t:
            return
        self.pim.integrateMeasurement(f, w, t_end - self.t)
        self.t = t_end
        if self.t - self._kf.t >= self.gcfg.keyframe_interval_s - 1e-9:
            self._commit([])

    def prediction(self) -> tuple[NominalState, np.ndarray]:
        return predict(self._kf, self.pim)

    def fork(self) -> GtsamHead:
        return GtsamHead(self._kf, copy.copy(self.pim), self.t)

    def keyframes(self) -> int:
        return self._kf.index + 1

    def prediction_augmented(self) -> tuple[NominalState, np.ndarray]:
        return predict_augmented(self._kf, self.pim, self._walks)

    def innovation(self, m: Checked) -> Innovation:
        s, p = self.prediction_augmented()
        return innovation(m, s, p, self._kf.sensor_biases)

    def sensor_biases(self) -> tuple[np.ndarray, np.ndarray]:
        return self._kf.sensor_biases.copy(), np.sqrt(np.diag(self._kf.cov)[BARO_BIAS:])

    def take_pending(self, old: Backend) -> None:
        """Baro and heading samples gated since `old`'s last keyframe (innovations against the
        same nominal state) go into this backend's next keyframe instead."""
        if isinstance(old, GtsamBackend):
            for kind, samples in old._aux.items():
                self._aux[kind].extend(samples)

    # -- Backend
    def fuse(self, m: Checked, inn: Innovation) -> None:
        if m.kind in ("baro", "heading"):
            self._aux[m.kind].append((float(inn.y[0]), float(m.r[0, 0]), m.t))
            return
        k = self._target_index()
        g = self.cfg.gate
        factors = [gtsam.GPSFactor(X(k), m.z[:3], robust(gtsam.noiseModel.Gaussian.Covariance(m.r[:3, :3]), g.kernel,
                                                         g.kernel_k))]
        if m.kind == "gps":
            factors.append(gtsam.PriorFactorVector(V(k), m.z[3:], robust(gtsam.noiseModel.Gaussian.Covariance(
                m.r[3:, 3:]), g.kernel, g.kernel_k)))
        elif m.has_yaw:
            noise = robust(gtsam.noiseModel.Isotropic.Sigma(1, float(np.sqrt(m.r[3, 3]))), g.kernel, g.kernel_k)
            factors.append(heading_factor(X(k), float(m.z[3]), noise))
        self._commit(factors)

    # -- internals
    def _target_index(self) -> int:
        return self._kf.index if self.t - self._kf.t < MIN_KEYFRAME_DT else self._kf.index + 1

    def _commit(self, factors: list) -> None:
        """Add a keyframe at `self.t` with `factors` (or attach them to the current keyframe
        when it is less than MIN_KEYFRAME_DT old), update the smoother, read the new state."""
        k = self._target_index()
        new = k != self._kf.index
        graph = gtsam.NonlinearFactorGraph()
        values = gtsam.Values()
        if new:
            kf = self._kf
            graph.add(gtsam.CombinedImuFactor(X(kf.index), V(kf.index), X(k), V(k), B(kf.index), B(k), self.pim))
            nav = self.pim.predict(gtsam.NavState(kf.pose, kf.vel), kf.bias)
            values.insert(X(k), nav.pose())
            values.insert(V(k), nav.velocity())
            values.insert(B(k), kf.bias)
            for key, walk, mean in zip((Z, H), self._walks, kf.sensor_biases):
                noise = gtsam.noiseModel.Isotropic.Sigma(1, float(walk * np.sqrt(self.t - kf.t)))
                graph.add(gtsam.BetweenFactorVector(key(kf.index), key(k), np.zeros(1), noise))
                values.insert(key(k), np.array([mean]))
            pose, vel, t_key = nav.pose(), nav.velocity(), self.t
        else:
            pose, vel, t_key = self._kf.pose, self._kf.vel, self._kf.t
        for f in factors:
            graph.add(f)
        self._add_aux(graph, k, pose, vel, t_key)
        start = time.perf_counter()
        self._update(graph, values, k if new else None, t_key)
        self._kf = self._read(k, t_key)
        self.update_seconds.append(time.perf_counter() - start)
        if len(self.update_seconds) > 100_000:
            del self.update_seconds[:50_000]
        if new:  # else the (sub-millisecond) preintegration since the keyframe stays valid
            self.pim.resetIntegrationAndSetBias(self._kf.bias)
        self.version += 1

    def _add_aux(self, graph: gtsam.NonlinearFactorGraph, k: int, pose: gtsam.Pose3, vel: np.ndarray,
                 t_key: float) -> None:
        """One factor per aux stream: the information-weighted mean innovation of its samples
        since the last keyframe, on top of the keyframe's prediction."""
        g = self.cfg.gate
        for kind, samples in self._aux.items():
            if not samples:
                continue
            y, r, ts = np.array(samples).T
            info = float(np.sum(1.0 / r))
            mean = float(np.sum(y / r) / info)
            noise = robust(gtsam.noiseModel.Isotropic.Sigma(1, float(np.sqrt(1.0 / info))), g.kernel, g.kernel_k)
            if kind == "baro":
                lead = max(t_key - float(np.sum(ts / r) / info), 0.0)
                target = float(-pose.translation()[2]) + float(vel[2]) * lead + self._kf.sensor_biases[0] + mean
                graph.add(altitude_factor(X(k), V(k), Z(k), target, lead, noise))
            else:  # yaw drifts by the gyro-bias error over < 1 s: negligible against compass noise
                target = yaw_of(pose.rotation().matrix()) + self._kf.sensor_biases[1] + mean
                graph.add(heading_factor(X(k), target, noise, bias_key=H(k)))
            samples.clear()

    def _update(self, graph: gtsam.NonlinearFactorGraph, values: gtsam.Values, k: int | None, t: float) -> None:
        if self._fls is not None:
            stamps = gtsam.FixedLagSmootherKeyTimestampMap()
            if k is not None:
                for key in (X(k), V(k), B(k), Z(k), H(k)):
                    stamps.insert((key, t))
            self._fls.update(graph, values, stamps)
            for _ in range(self.gcfg.extra_updates):
                self._fls.update(gtsam.NonlinearFactorGraph(), gtsam.Values(), gtsam.FixedLagSmootherKeyTimestampMap())
        else:
            self._isam.update(graph, values)
            for _ in range(self.gcfg.extra_updates):
                self._isam.update()

    def _read(self, k: int, t: float) -> Keyframe:
        solver = self._fls if self._fls is not None else self._isam
        pose = solver.calculateEstimatePose3(X(k))
        vel = np.asarray(solver.calculateEstimateVector(V(k)), float)
        bias = solver.calculateEstimateConstantBias(B(k))
        biases = np.array([float(np.asarray(solver.calculateEstimateVector(key(k)), float)[0]) for key in (Z, H)])
        isam = self._fls.getISAM2() if self._fls is not None else self._isam
        keys = [X(k), V(k), B(k), Z(k), H(k)]
        joint = isam.jointMarginalCovariance(keys)
        dims = (6, 3, 6, 1, 1)
        offs = np.cumsum((0,) + dims)
        cov = np.zeros((N_AUGMENTED, N_AUGMENTED))
        for a, ka in enumerate(keys):
            for b, kb in enumerate(keys):
                cov[offs[a]:offs[a + 1], offs[b]:offs[b + 1]] = joint.at(ka, kb)
        return Keyframe(k, t, pose, vel, bias, 0.5 * (cov + cov.T), sensor_biases=biases)


class GtsamEstimator(FusionEstimator):
    """Factor-graph estimator (iSAM2 / fixed-lag smoother) behind the common interface."""

    name = "gtsam"

    def __init__(self, config: EstimatorConfig, gtsam_config: GtsamConfig | None = None) -> None:
        self.gcfg = gtsam_config if gtsam_config is not None else GtsamConfig()
        if not isinstance(self.gcfg, GtsamConfig):
            raise EstimatorError(f"gtsam_config: expected a GtsamConfig, got {type(self.gcfg).__name__}")
        super().__init__(config)

    def _make_backend(self, init: InitialState) -> GtsamBackend:
        return GtsamBackend(init, self.cfg, self.gcfg)

    @property
    def update_seconds(self) -> list[float]:
        """Wall time of each keyframe update so far (solver update + marginals)."""
        return self._backend.update_seconds if self._backend is not None else []
