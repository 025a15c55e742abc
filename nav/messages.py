"""The message types every component talks in.

All positions are in the scenario's local NED frame (metres, `nav.geo.LocalFrame`), velocities
in NED m/s, attitudes as body(FRD)->NED quaternions (w, x, y, z), covariances in NED m² (full
3x3 unless a field says otherwise), time in float seconds since the scenario start.
A recorded flight or an autopilot log produces the same types, so replay and live runs drive
the same code. Constructors check shapes and finiteness and raise `MeasurementError` naming
the field; they are cheap enough for 200 Hz streams.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field

import numpy as np

from orthonav.nav.errors import MeasurementError


def _vec(obj, name: str, size: int = 3) -> None:
    value = np.asarray(getattr(obj, name), dtype=np.float64)
    if value.shape != (size,) or not np.isfinite(value).all():
        raise MeasurementError(f"{type(obj).__name__}.{name}: expected {size} finite numbers, got {getattr(obj, name)!r}")
    object.__setattr__(obj, name, value)


def _mat(obj, name: str, size: int = 3, allow_none: bool = False) -> None:
    raw = getattr(obj, name)
    if raw is None and allow_none:
        return
    value = np.asarray(raw, dtype=np.float64)
    if value.shape != (size, size) or not np.isfinite(value).all():
        raise MeasurementError(f"{type(obj).__name__}.{name}: expected a finite {size}x{size} matrix, got shape {value.shape}")
    object.__setattr__(obj, name, value)


def _time(obj, name: str = "t") -> None:
    t = getattr(obj, name)
    try:
        t = float(t)
    except (TypeError, ValueError):
        raise MeasurementError(f"{type(obj).__name__}.{name}: expected a time in seconds, got {t!r}") from None
    if not math.isfinite(t):
        raise MeasurementError(f"{type(obj).__name__}.{name}: expected a finite time, got {t}")
    object.__setattr__(obj, name, t)


def _scalar(obj, name: str, positive: bool = False) -> None:
    v = getattr(obj, name)
    try:
        v = float(v)
    except (TypeError, ValueError):
        raise MeasurementError(f"{type(obj).__name__}.{name}: expected a number, got {v!r}") from None
    if not math.isfinite(v) or (positive and v <= 0):
        raise MeasurementError(f"{type(obj).__name__}.{name}: expected a {'positive' if positive else 'finite'} number, got {v}")
    object.__setattr__(obj, name, v)


def trusted(cls: type, **fields):
    """An instance of the message dataclass `cls` from `fields` without `__post_init__`'s checks.

    For producers that built every field themselves in the checked types and shapes (float
    times, finite float64 arrays): the simulator's truth and sensors at 200 Hz, where the
    re-validation cost more than the sampling. Every field must be given; anything taking
    outside data uses the public constructor."""
    obj = object.__new__(cls)
    obj.__dict__.update(fields)  # frozen dataclasses block setattr, not their instance dict
    return obj


@dataclass(frozen=True)
class ImuSample:
    """One IMU sample. `specific_force` f = a - g in body FRD (m/s², level at rest ≈ (0, 0, -9.81));
    `angular_rate` inertial body rate in FRD (rad/s); `dt` the interval it integrates over (s)."""

    t: float
    specific_force: np.ndarray
    angular_rate: np.ndarray
    dt: float

    def __post_init__(self) -> None:
        _time(self)
        _vec(self, "specific_force")
        _vec(self, "angular_rate")
        _scalar(self, "dt", positive=True)


@dataclass(frozen=True)
class GpsFix:
    """A GNSS position/velocity fix converted to the local frame. `cov_position` NED m²."""

    t: float
    position_ned: np.ndarray
    velocity_ned: np.ndarray
    cov_position: np.ndarray
    cov_velocity: np.ndarray

    def __post_init__(self) -> None:
        _time(self)
        _vec(self, "position_ned")
        _vec(self, "velocity_ned")
        _mat(self, "cov_position")
        _mat(self, "cov_velocity")


@dataclass(frozen=True)
class BaroSample:
    """Barometric height (m, positive up) relative to the local frame's origin height, i.e. the
    measured value of -down; `sigma_m` its white-noise standard deviation as configured."""

    t: float
    height_m: float
    sigma_m: float

    def __post_init__(self) -> None:
        _time(self)
        _scalar(self, "height_m")
        _scalar(self, "sigma_m", positive=True)


@dataclass(frozen=True)
class HeadingSample:
    """True heading (yaw of body x-axis from north, rad, (-pi, pi]) from a magnetometer/compass
    already corrected for declination; `sigma_rad` its white-noise standard deviation."""

    t: float
    yaw_rad: float
    sigma_rad: float

    def __post_init__(self) -> None:
        _time(self)
        _scalar(self, "yaw_rad")
        _scalar(self, "sigma_rad", positive=True)


@dataclass(frozen=True)
class CameraFrame:
    """A camera image. `image` HxW uint8 grayscale or HxWx3 uint8 RGB; `valid` optional HxW bool
    mask (False where the simulated footprint left the map); `index` counts frames from 0."""

    t: float
    image: np.ndarray
    index: int = 0
    valid: np.ndarray | None = None

    def __post_init__(self) -> None:
        _time(self)
        img = np.asarray(self.image)
        if img.dtype != np.uint8 or img.ndim not in (2, 3) or (img.ndim == 3 and img.shape[2] != 3):
            raise MeasurementError(f"CameraFrame.image: expected HxW or HxWx3 uint8, got {img.dtype} {img.shape}")
        if self.valid is not None:
            valid = np.asarray(self.valid, dtype=bool)
            if valid.shape != img.shape[:2]:
                raise MeasurementError(f"CameraFrame.valid: expected shape {img.shape[:2]}, got {valid.shape}")
            object.__setattr__(self, "valid", valid)

    @property
    def gray(self) -> np.ndarray:
        """The image as HxW uint8 grayscale (BT.601 luma for RGB)."""
        if self.image.ndim == 2:
            return self.image
        rgb = self.image.astype(np.float32)
        return np.clip(rgb @ np.array([0.299, 0.587, 0.114], np.float32) + 0.5, 0, 255).astype(np.uint8)


UNKNOWN_YAW_SIGMA = math.pi / math.sqrt(3.0)  # 1σ of a heading uniform over the circle (rad)


@dataclass(frozen=True)
class AbsoluteFix:
    """An absolute horizontal(+vertical) position of the camera from map matching.

    `t` is the capture time of the frame it came from; `t_arrival` when the estimator may see it
    (capture + processing latency). `position_ned` is the camera's position, `cov_position` its
    NED covariance (m²). The diagnostics say how the fix was made.

    `prior_sigma_m` > 0 marks a relocalization fix searched around a prior WIDER than the
    estimator's own covariance (the estimator went too long without a fix, so its covariance
    is not to be trusted): the estimator widens its horizontal position uncertainty to at least
    this 1σ before gating and fusing the fix (see nav.estimators.fusion). 0: an ordinary fix.

    `yaw_rad` / `yaw_sigma_rad` > 0: the vehicle's heading (body x-axis from north, rad) that
    the camera pose gave (PnP), an absolute heading independent of the compass; sigma 0: the
    fix carries no heading. `prior_yaw_sigma_rad` > 0 marks a heading found without trusting
    the prior's (the localizer tried every heading): when the prior's heading disagrees beyond
    the gate, the estimator widens its heading uncertainty to this 1σ before gating, as it does
    the position for `prior_sigma_m`. 0: the heading is gated against the prior as it is."""

    t: float
    position_ned: np.ndarray
    cov_position: np.ndarray
    t_arrival: float
    source: str = "matcher"
    n_matches: int = 0
    n_inliers: int = 0
    score: float = 0.0
    prior_sigma_m: float = 0.0
    yaw_rad: float = 0.0
    yaw_sigma_rad: float = 0.0
    prior_yaw_sigma_rad: float = 0.0

    def __post_init__(self) -> None:
        _time(self)
        _time(self, "t_arrival")
        _vec(self, "position_ned")
        _mat(self, "cov_position")
        for name, meaning in (("prior_sigma_m", "an ordinary fix"), ("yaw_sigma_rad", "no heading"),
                              ("prior_yaw_sigma_rad", "the heading gated as it is")):
            _scalar(self, name)
            if getattr(self, name) < 0:
                raise MeasurementError(f"AbsoluteFix.{name}: expected >= 0 (0: {meaning}), got {getattr(self, name)}")
        _scalar(self, "yaw_rad")
        if self.t_arrival < self.t:
            raise MeasurementError(f"AbsoluteFix.t_arrival ({self.t_arrival}) is before its capture time t ({self.t})")

    @property
    def has_yaw(self) -> bool:
        """Whether the fix carries a heading (`yaw_sigma_rad` > 0)."""
        return self.yaw_sigma_rad > 0
        if self.t_arrival < self.t:
            raise MeasurementError(f"AbsoluteFix.t_arrival ({self.t_arrival}) is before its capture time t ({self.t})")


class EstimatorStatus(str, enum.Enum):
    HEALTHY = "healthy"
    DEGRADED = "degraded"
    FAILED = "failed"


# Order of the states in NavEstimate.covariance (error state, 15 x 15).
STATE_ORDER = ("pos_n", "pos_e", "pos_d", "vel_n", "vel_e", "vel_d", "att_x", "att_y", "att_z",
               "ba_x", "ba_y", "ba_z", "bg_x", "bg_y", "bg_z")


@dataclass(frozen=True)
class NavEstimate:
    """The estimator's state at time `t`. `covariance` is the 15x15 error-state covariance in
    the order of `STATE_ORDER` (attitude error as a rotation vector in rad, NED); biases are in
    body FRD (m/s², rad/s)."""

    t: float
    position_ned: np.ndarray
    velocity_ned: np.ndarray
    attitude: np.ndarray
    accel_bias: np.ndarray
    gyro_bias: np.ndarray
    covariance: np.ndarray
    status: EstimatorStatus = EstimatorStatus.HEALTHY
    reason: str = ""

    def __post_init__(self) -> None:
        _time(self)
        _vec(self, "position_ned")
        _vec(self, "velocity_ned")
        _vec(self, "attitude", 4)
        _vec(self, "accel_bias")
        _vec(self, "gyro_bias")
        _mat(self, "covariance", 15)
        object.__setattr__(self, "status", EstimatorStatus(self.status))

    @property
    def cov_position(self) -> np.ndarray:
        return self.covariance[:3, :3]


@dataclass(frozen=True)
class TruthState:
    """The true vehicle state (scoring only; never fed to an estimator or localizer).

    Geodetic fields are WGS84 (deg, m above the ellipsoid); the rest follows the module
    conventions. `height_agl_m` is height above the terrain under the vehicle."""

    t: float
    position_ned: np.ndarray
    velocity_ned: np.ndarray
    attitude: np.ndarray
    angular_rate: np.ndarray
    specific_force: np.ndarray
    lat_deg: float
    lon_deg: float
    height_m: float
    height_agl_m: float
    airspeed_mps: float = 0.0
    extra: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        _time(self)
        for name in ("position_ned", "velocity_ned", "angular_rate", "specific_force"):
            _vec(self, name)
        _vec(self, "attitude", 4)
        for name in ("lat_deg", "lon_deg", "height_m", "height_agl_m", "airspeed_mps"):
            _scalar(self, name)
