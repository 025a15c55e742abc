"""The estimator interface, its configuration, and the records it keeps about its inputs.

Every estimator (GTSAM factor graph, EKF) takes the same `nav.messages` measurements through
`push` and answers `estimate(t)` with a `NavEstimate`; a bad measurement is rejected with a
reason code and counted, never raised out of `push`. Configuration errors raise
`EstimatorError` at construction, naming the field.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections import Counter, deque
from dataclasses import dataclass, field

import numpy as np

from orthonav.nav.baro_model import BARO_BIAS_RANDOM_WALK
from orthonav.nav.errors import EstimatorError
from orthonav.nav.imu_model import ImuNoise
from orthonav.nav.messages import NavEstimate
from orthonav.nav.rotation import quat_normalize, quat_to_dcm
from orthonav.nav.validate import as_vector, non_negative, positive

# Reason codes of rejected measurements (stable strings: tests, logs and reports key on them).
INVALID = "invalid"  # wrong shape, NaN/inf, implausible magnitude
BAD_COVARIANCE = "bad_covariance"  # not symmetric positive definite, or implausibly small
TIME_NOT_INCREASING = "time_not_increasing"  # IMU time did not move forward
TOO_LATE = "too_late"  # older than the processed horizon (latency above max_latency_s)
GATE = "gate"  # Mahalanobis gate against the prediction
NOT_INITIALIZED = "not_initialized"  # arrived before the estimator had an initial state
GEOMETRY = "geometry"  # unobservable at this attitude (heading near +-90 deg pitch)
FAILED = "estimator_failed"  # the estimator is in the failed state
AHEAD = "ahead_of_imu"  # stamped further ahead of the newest IMU sample than max_lead_s (clock error)
UNSUPPORTED = "unsupported_type"  # not a measurement type estimators consume

KINDS = ("imu", "fix", "gps", "baro", "heading")


def _sigma3(value, name: str, upper: float = math.inf) -> np.ndarray:
    """A per-axis sigma given as one number or three, each > 0 (and <= upper)."""
    arr = np.broadcast_to(np.asarray(value, dtype=np.float64), (3,)) if np.ndim(value) == 0 else np.asarray(value, float)
    arr = as_vector(arr, 3, name, EstimatorError)
    if np.any(arr <= 0) or np.any(arr > upper):
        raise EstimatorError(f"{name}: expected sigmas in (0, {upper}], got {arr.tolist()}")
    return arr.copy()


@dataclass(frozen=True)
class PriorInit:
    """Start from a stated prior at time `t` (None: the end of the first IMU sample).

    Sigmas are 1-sigma per axis: position NED (m), velocity NED (m/s), attitude as (roll,
    pitch, yaw) errors in rad applied in NED; bias sigmas default to the IMU's turn-on spread
    (floored, a zero prior sigma makes the problem singular)."""

    position_ned: np.ndarray
    velocity_ned: np.ndarray
    attitude: np.ndarray
    position_sigma_m: float | np.ndarray = 5.0
    velocity_sigma_mps: float | np.ndarray = 0.5
    attitude_sigma_rad: float | np.ndarray = (0.02, 0.02, 0.05)
    t: float | None = None
    accel_bias: np.ndarray = field(default_factory=lambda: np.zeros(3))
    gyro_bias: np.ndarray = field(default_factory=lambda: np.zeros(3))
    accel_bias_sigma: float | None = None
    gyro_bias_sigma: float | None = None

    def __post_init__(self) -> None:
        set_ = lambda n, v: object.__setattr__(self, n, v)  # noqa: E731
        set_("position_ned", as_vector(self.position_ned, 3, "init.position_ned", EstimatorError))
        set_("velocity_ned", as_vector(self.velocity_ned, 3, "init.velocity_ned", EstimatorError))
        q = as_vector(self.attitude, 4, "init.attitude", EstimatorError)
        if abs(np.linalg.norm(q) - 1.0) > 1e-3:
            raise EstimatorError(f"init.attitude: expected a unit quaternion (w, x, y, z), got norm {np.linalg.norm(q):.6f}")
        set_("attitude", quat_normalize(q))
        set_("position_sigma_m", _sigma3(self.position_sigma_m, "init.position_sigma_m"))
        set_("velocity_sigma_mps", _sigma3(self.velocity_sigma_mps, "init.velocity_sigma_mps"))
        set_("attitude_sigma_rad", _sigma3(self.attitude_sigma_rad, "init.attitude_sigma_rad", upper=math.pi))
        set_("accel_bias", as_vector(self.accel_bias, 3, "init.accel_bias", EstimatorError))
        set_("gyro_bias", as_vector(self.gyro_bias, 3, "init.gyro_bias", EstimatorError))
        if self.t is not None:
            set_("t", float(as_vector([self.t], 1, "init.t", EstimatorError)[0]))
        for name in ("accel_bias_sigma", "gyro_bias_sigma"):
            if getattr(self, name) is not None:
                positive(getattr(self, name), f"init.{name}", EstimatorError)

    @classmethod
    def from_estimate(cls, est: NavEstimate, inflate: float = 1.0) -> PriorInit:
        """A prior from another estimate (restart after a failure, or hand-over between
        estimators): its state and per-axis sigmas (cross-correlations dropped), inflated."""
        cov = np.asarray(est.covariance, float)
        sig = lambda sl: np.sqrt(np.clip(np.diag(cov)[sl], 1e-18, None)) * float(inflate)  # noqa: E731
        c = quat_to_dcm(est.attitude)
        yaw = float(np.arctan2(c[1, 0], c[0, 0]))
        rz = np.array([[np.cos(yaw), -np.sin(yaw), 0.0], [np.sin(yaw), np.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
        att = np.sqrt(np.clip(np.diag(rz.T @ cov[6:9, 6:9] @ rz), 1e-18, None)) * float(inflate)
        return cls(est.position_ned, est.velocity_ned, est.attitude, sig(slice(0, 3)), sig(slice(3, 6)),
                   np.minimum(att, math.pi), t=est.t, accel_bias=est.accel_bias, gyro_bias=est.gyro_bias,
                   accel_bias_sigma=float(np.max(sig(slice(9, 12)))), gyro_bias_sigma=float(np.max(sig(slice(12, 15)))))


@dataclass(frozen=True)
class GpsInit:
    """Wait for GPS before a denial window: initialize once `min_fixes` GpsFix span at least
    `min_span_s`. Position and velocity come from the last fix (its covariances), roll and
    pitch from aligning the mean specific force with the GPS-derived acceleration, yaw from
    the latest HeadingSample (its sigma widened by the compass bias prior) or, without one,
    the GPS course when the horizontal speed is at least `min_course_speed_mps` (a
    fixed-wing's course differs from its heading by the crab angle, hence the larger
    `course_yaw_sigma_rad`)."""

    min_fixes: int = 3
    min_span_s: float = 1.0
    roll_pitch_sigma_rad: float = 0.03
    course_yaw_sigma_rad: float = 0.2
    min_course_speed_mps: float = 3.0
    accel_bias_sigma: float | None = None
    gyro_bias_sigma: float | None = None

    def __post_init__(self) -> None:
        if isinstance(self.min_fixes, bool) or not isinstance(self.min_fixes, int) or self.min_fixes < 2:
            raise EstimatorError(f"init.min_fixes: expected an integer >= 2, got {self.min_fixes!r}")
        non_negative(self.min_span_s, "init.min_span_s", EstimatorError)
        positive(self.roll_pitch_sigma_rad, "init.roll_pitch_sigma_rad", EstimatorError)
        positive(self.course_yaw_sigma_rad, "init.course_yaw_sigma_rad", EstimatorError)
        positive(self.min_course_speed_mps, "init.min_course_speed_mps", EstimatorError)
        for name in ("accel_bias_sigma", "gyro_bias_sigma"):
            if getattr(self, name) is not None:
                positive(getattr(self, name), f"init.{name}", EstimatorError)


KERNELS = ("huber", "cauchy", "none")


@dataclass(frozen=True)
class GateConfig:
    """Outlier handling shared by both estimators.

    A measurement whose NIS against the prediction exceeds chi2.ppf(`probability`, dof) is
    rejected (reason "gate"); probability 1 disables the gate. Accepted ones go in under a robust kernel with threshold
    `kernel_k` (whitened residual norm): noiseModel.Robust in GTSAM, the equivalent
    reweighting of R in the EKF."""

    probability: float = 0.999
    kernel: str = "huber"
    kernel_k: float = 3.0

    def __post_init__(self) -> None:
        p = positive(self.probability, "gate.probability", EstimatorError)
        if p > 1.0:
            raise EstimatorError(f"gate.probability: expected a probability in (0, 1] (1 disables the gate), got {p}")
        if self.kernel not in KERNELS:
            raise EstimatorError(f"gate.kernel: expected one of {KERNELS}, got {self.kernel!r}")
        positive(self.kernel_k, "gate.kernel_k", EstimatorError)

    def weight(self, whitened_norm: float) -> float:
        """IRLS weight of the kernel at a whitened residual norm (1 for 'none')."""
        d = float(whitened_norm)
        if self.kernel == "huber":
            return 1.0 if d <= self.kernel_k else self.kernel_k / d
        if self.kernel == "cauchy":
            return 1.0 / (1.0 + (d / self.kernel_k) ** 2)
        return 1.0


@dataclass(frozen=True)
class EstimatorConfig:
    """What every estimator needs. Units SI; times in seconds.

    `max_latency_s`: measurements are fused in capture-time order this far behind the newest
    IMU sample; a measurement older than that horizon is rejected as "too_late" (the head
    estimate is IMU-predicted from the horizon, so output latency is not affected).
    `fix_timeout_s` / `max_horizontal_sigma_m`: when no absolute fix was accepted for that
    long, or the horizontal 1-sigma (largest axis of the NE ellipse) outgrows it, the status
    becomes degraded and `relocalization()` says so.
    `max_lead_s`: a measurement stamped further ahead of the newest IMU sample is rejected
    ("ahead_of_imu"), so a bad clock cannot park it in the queue for ever.
    `earth_rate_ned`: rotation rate of the nav frame seen by inertial gyros (zero: ignored;
    see nav.estimators.strapdown).
    `baro_bias_random_walk` (m/sqrt(s)) / `baro_bias_sigma_m` (m): the barometer bias state
    (baro height = -down + bias + noise), a random walk from a zero-mean prior of that sigma.
    Without it thousands of averaged baro samples shrink the vertical sigma far below the
    drifting bias. The density defaults to the simulator's (nav.baro_model); the prior sigma
    must be > 0 (a real baro's turn-on offset relative to the initial height is metres; the
    simulator's default turn-on spread is 0, so the default is a small floor).
    `heading_bias_sigma_rad` (rad) / `heading_bias_random_walk` (rad/sqrt(s)): the compass bias
    state (HeadingSample = yaw + bias + noise), a random walk from a zero-mean prior of that
    sigma. A compass near steel, motors or power lines, or poorly calibrated, is tens of degrees
    off; without the state the estimator trusts it over GPS and the camera. The bias is observed
    by GPS velocity in manoeuvres and by the visual yaw of fixes (`AbsoluteFix.yaw_rad`).
    `heading_reject_widen_s`: when every HeadingSample for this long was gated out (the bias
    changed: a disturbance, a wrong prior), the bias is widened to an unknown heading
    (`UNKNOWN_YAW_SIGMA`) so that the compass is re-learnt instead of ignored for ever; the
    attitude itself is not widened (0 disables)."""

    imu: ImuNoise
    init: PriorInit | GpsInit
    gravity_mps2: float = 9.80665
    earth_rate_ned: tuple[float, float, float] = (0.0, 0.0, 0.0)
    max_latency_s: float = 0.5
    gate: GateConfig = GateConfig()
    fix_timeout_s: float = 10.0
    max_horizontal_sigma_m: float = 50.0
    max_extrapolation_s: float = 0.1
    max_lead_s: float = 1.0
    max_imu_gap_s: float = 0.1
    max_specific_force_mps2: float = 500.0
    max_angular_rate_rps: float = 35.0
    min_fix_sigma_m: float = 1e-3
    baro_bias_random_walk: float = BARO_BIAS_RANDOM_WALK
    baro_bias_sigma_m: float = 0.05
    heading_bias_sigma_rad: float = 0.35
    heading_bias_random_walk: float = 1e-3
    heading_reject_widen_s: float = 5.0

    def __post_init__(self) -> None:
        if not isinstance(self.imu, ImuNoise):
            raise EstimatorError(f"imu: expected a nav.imu_model.ImuNoise, got {type(self.imu).__name__}")
        for name in ("accelerometer_noise_density", "accelerometer_random_walk", "gyroscope_noise_density",
                     "gyroscope_random_walk"):
            if getattr(self.imu, name) <= 0:
                raise EstimatorError(f"imu.{name}: must be > 0 for estimation (a zero density makes the process "
                                     f"noise singular), got {getattr(self.imu, name)}")
        if not isinstance(self.init, (PriorInit, GpsInit)):
            raise EstimatorError(f"init: expected PriorInit or GpsInit, got {type(self.init).__name__}")
        if not isinstance(self.gate, GateConfig):
            raise EstimatorError(f"gate: expected a GateConfig, got {type(self.gate).__name__}")
        positive(self.gravity_mps2, "gravity_mps2", EstimatorError)
        object.__setattr__(self, "earth_rate_ned", tuple(as_vector(self.earth_rate_ned, 3, "earth_rate_ned",
                                                                   EstimatorError).tolist()))
        for name in ("max_latency_s", "max_extrapolation_s", "max_lead_s", "heading_reject_widen_s"):
            non_negative(getattr(self, name), name, EstimatorError)
        for name in ("fix_timeout_s", "max_horizontal_sigma_m", "max_imu_gap_s", "max_specific_force_mps2",
                     "max_angular_rate_rps", "min_fix_sigma_m", "baro_bias_random_walk", "baro_bias_sigma_m",
                     "heading_bias_sigma_rad", "heading_bias_random_walk"):
            positive(getattr(self, name), name, EstimatorError)

    def bias_sigmas(self) -> tuple[float, float]:
        """Prior sigmas of the accel/gyro biases: the init's, else the IMU's turn-on spread,
        floored at what ten minutes of the bias random walk would reach."""
        floor_a = self.imu.accelerometer_random_walk * math.sqrt(600.0)
        floor_g = self.imu.gyroscope_random_walk * math.sqrt(600.0)
        sa = self.init.accel_bias_sigma or max(self.imu.accelerometer_bias_sigma, floor_a)
        sg = self.init.gyro_bias_sigma or max(self.imu.gyroscope_bias_sigma, floor_g)
        return sa, sg


@dataclass(frozen=True)
class MeasurementRejection:
    """One rejected measurement: when, which stream, the reason code and a readable message."""

    t: float
    kind: str
    code: str
    message: str


@dataclass(frozen=True)
class NisRecord:
    """NIS of an accepted absolute fix against the prediction (dof 3 for a fix, 6 for GPS)."""

    t: float
    kind: str
    nis: float
    dof: int


@dataclass(frozen=True)
class Relocalization:
    """Whether the estimate needs an absolute re-fix, and why."""

    needed: bool
    horizontal_sigma_m: float
    seconds_since_fix: float
    reason: str


class MeasurementLog:
    """Counters of accepted and rejected measurements per stream, the recent rejections, and
    the NIS of accepted fixes."""

    def __init__(self, keep_rejections: int = 200) -> None:
        self.accepted: Counter[str] = Counter()
        self.rejected: dict[str, Counter[str]] = {}
        self.recent_rejections: deque[MeasurementRejection] = deque(maxlen=keep_rejections)
        self.nis: list[NisRecord] = []

    def accept(self, kind: str) -> None:
        self.accepted[kind] += 1

    def reject(self, t: float, kind: str, code: str, message: str) -> None:
        self.rejected.setdefault(kind, Counter())[code] += 1
        self.recent_rejections.append(MeasurementRejection(t, kind, code, message))

    def n_rejected(self, kind: str | None = None, code: str | None = None) -> int:
        kinds = [kind] if kind is not None else list(self.rejected)
        return sum(c[code] if code is not None else sum(c.values()) for k in kinds for c in [self.rejected.get(k, Counter())])

    def summary(self) -> dict:
        """Plain-dict snapshot (for metrics.json and logs)."""
        return {
            "accepted": dict(self.accepted),
            "rejected": {k: dict(v) for k, v in self.rejected.items()},
            "n_nis": len(self.nis),
        }


class Estimator(ABC):
    """One interface for every estimator. Push measurements in arrival order; fixes may
    arrive late (capture time `t` up to `max_latency_s` behind the newest IMU sample)."""

    log: MeasurementLog

    @abstractmethod
    def push(self, measurement) -> bool:
        """Take one measurement (ImuSample, AbsoluteFix, GpsFix, BaroSample, HeadingSample).
        Returns False when it was rejected at once (see `log` for the reason); measurements
        queued for fusion may still be rejected later (gate). Never raises for bad data."""

    @abstractmethod
    def estimate(self, t: float | None = None) -> NavEstimate:
        """The state at `t` (default: the newest IMU time), IMU-predicted from the fused
        horizon, with status healthy/degraded/failed and a reason. Raises EstimatorError
        only for a `t` outside [fused horizon, newest IMU + max_extrapolation_s] (a caller
        bug, not bad data)."""

    @abstractmethod
    def relocalization(self, t: float | None = None) -> Relocalization:
        """Whether horizontal uncertainty outgrew the threshold or no fix was accepted for
        `fix_timeout_s` (what a relocalization step keys on)."""

    @property
    def nis(self) -> list[NisRecord]:
        return self.log.nis

    @property
    def heading_bias(self) -> tuple[float, float]:
        """The compass bias estimate and its 1σ (rad); (0, NaN) where it is not modelled."""
        return 0.0, math.nan
