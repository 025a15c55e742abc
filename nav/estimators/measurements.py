"""Measurement checks and measurement models shared by every estimator.

`check` re-validates a measurement on the estimator path (objects can bypass the
constructors' checks, e.g. when deserialized), returning a (code, message) rejection or the
validated arrays. `innovation` turns a checked measurement and a predicted state into the
residual, Jacobian (in `STATE_ORDER`), noise and NIS that gating and fusion use.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from functools import lru_cache

import numpy as np
from scipy.stats import chi2

from orthonav.nav.estimators.base import BAD_COVARIANCE, GEOMETRY, INVALID, UNSUPPORTED, EstimatorConfig
from orthonav.nav.estimators.strapdown import ATT, POS, VEL, NominalState, yaw_of
from orthonav.nav.messages import AbsoluteFix, BaroSample, GpsFix, HeadingSample, ImuSample
from orthonav.nav.rotation import wrap_angle

_NO_COV = np.zeros((0, 0))
KIND_OF = {ImuSample: "imu", AbsoluteFix: "fix", GpsFix: "gps", BaroSample: "baro", HeadingSample: "heading"}


class Rejected(Exception):
    """Internal: a measurement failed a check (code, message)."""

    def __init__(self, code: str, message: str) -> None:
        super().__init__(message)
        self.code = code
        self.message = message


@dataclass(frozen=True)
class Checked:
    """A validated measurement: its stream, time, and the arrays the models read."""

    kind: str
    t: float
    z: np.ndarray  # fix: position (+yaw); gps: position + velocity; baro: [height]; heading: [yaw]; imu: [f, w]
    r: np.ndarray  # measurement covariance (imu: unused, shape (0, 0))
    dt: float = 0.0  # imu only
    prior_sigma: float = 0.0  # fix only: AbsoluteFix.prior_sigma_m (widen before gating; 0: no)
    prior_yaw_sigma: float = 0.0  # fix only: AbsoluteFix.prior_yaw_sigma_rad (0: no heading widening)

    @property
    def has_yaw(self) -> bool:
        """A fix that carries the camera's heading (z[3])."""
        return self.kind == "fix" and self.z.shape[0] == 4


@dataclass(frozen=True)
class Innovation:
    kind: str
    t: float
    y: np.ndarray
    h: np.ndarray
    r: np.ndarray
    s: np.ndarray
    nis: float

    @property
    def dof(self) -> int:
        return int(self.y.shape[0])


def kind_of(measurement) -> str:
    kind = KIND_OF.get(type(measurement))
    if kind is None:
        raise Rejected(UNSUPPORTED, f"{type(measurement).__name__} is not a measurement estimators consume "
                                    f"(expected one of {[c.__name__ for c in KIND_OF]})")
    return kind


def _array(m, name: str, shape: tuple[int, ...]) -> np.ndarray:
    try:
        a = np.asarray(getattr(m, name), dtype=np.float64)
    except (TypeError, ValueError, AttributeError) as exc:
        raise Rejected(INVALID, f"{type(m).__name__}.{name}: not numeric ({exc})") from None
    if a.shape != shape:
        raise Rejected(INVALID, f"{type(m).__name__}.{name}: expected shape {shape}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise Rejected(INVALID, f"{type(m).__name__}.{name}: expected finite numbers, got {a.tolist()}")
    return a


def _time(m, name: str = "t") -> float:
    try:
        t = float(getattr(m, name))
    except (TypeError, ValueError, AttributeError):
        raise Rejected(INVALID, f"{type(m).__name__}.{name}: expected a time in seconds, got "
                                f"{getattr(m, name, None)!r}") from None
    if not math.isfinite(t):
        raise Rejected(INVALID, f"{type(m).__name__}.{name}: expected a finite time, got {t}")
    return t


def _covariance(m, name: str, size: int, min_sigma: float) -> np.ndarray:
    c = _array(m, name, (size, size))
    if not np.allclose(c, c.T, rtol=1e-6, atol=1e-12):
        raise Rejected(BAD_COVARIANCE, f"{type(m).__name__}.{name}: covariance is not symmetric")
    c = 0.5 * (c + c.T)
    low = float(np.min(np.linalg.eigvalsh(c)))
    if low < min_sigma**2:
        raise Rejected(BAD_COVARIANCE, f"{type(m).__name__}.{name}: covariance must be positive definite with "
                                       f"sigmas >= {min_sigma} (smallest eigenvalue {low:.3g})")
    return c


def _check_imu(m, t: float, cfg: EstimatorConfig) -> Checked:
    """The 200 Hz path: one array, one finiteness test."""
    try:
        z = np.concatenate([np.asarray(m.specific_force, dtype=np.float64).reshape(3),
                            np.asarray(m.angular_rate, dtype=np.float64).reshape(3)])
        dt = float(m.dt)
    except (TypeError, ValueError, AttributeError) as exc:
        raise Rejected(INVALID, f"ImuSample at t={t}: specific_force/angular_rate must be 3 numbers each and dt a "
                                f"number ({exc})") from None
    if not (np.isfinite(z).all() and math.isfinite(dt)):
        raise Rejected(INVALID, f"ImuSample at t={t}: expected finite numbers, got f={z[:3].tolist()} "
                                f"w={z[3:].tolist()} dt={dt}")
    if dt <= 0:
        raise Rejected(INVALID, f"ImuSample.dt: expected a positive interval, got {dt}")
    if np.abs(z[:3]).max() > cfg.max_specific_force_mps2 or np.abs(z[3:]).max() > cfg.max_angular_rate_rps:
        raise Rejected(INVALID, f"ImuSample at t={t}: implausible magnitude (|f| <= {cfg.max_specific_force_mps2} "
                                f"m/s², |w| <= {cfg.max_angular_rate_rps} rad/s expected), got f={z[:3].tolist()} "
                                f"w={z[3:].tolist()}")
    return Checked("imu", t, z, _NO_COV, dt)


def _optional_scalar(m, name: str) -> float:
    """A non-negative AbsoluteFix field that older objects may lack (0 when absent)."""
    value = float(_array(m, name, ())) if hasattr(m, name) else 0.0
    if value < 0:
        raise Rejected(INVALID, f"{type(m).__name__}.{name}: expected >= 0, got {value}")
    return value


def check(m, cfg: EstimatorConfig) -> Checked:
    """Validate a measurement for fusion or raise `Rejected` with a reason code."""
    kind = kind_of(m)
    t = _time(m)
    if kind == "imu":
        return _check_imu(m, t, cfg)
    if kind == "fix":
        t_arrival = _time(m, "t_arrival")
        if t_arrival < t:
            raise Rejected(INVALID, f"AbsoluteFix.t_arrival ({t_arrival}) is before its capture time t ({t})")
        prior_sigma, yaw_sigma, prior_yaw_sigma = (_optional_scalar(m, name) for name in
                                                   ("prior_sigma_m", "yaw_sigma_rad", "prior_yaw_sigma_rad"))
        z, r = _array(m, "position_ned", (3,)), _covariance(m, "cov_position", 3, cfg.min_fix_sigma_m)
        if yaw_sigma > 0:
            z = np.append(z, wrap_angle(float(_array(m, "yaw_rad", ()))))
            r = np.pad(r, ((0, 1), (0, 1)))
            r[3, 3] = yaw_sigma**2
        return Checked(kind, t, z, r, prior_sigma=prior_sigma, prior_yaw_sigma=prior_yaw_sigma)
    if kind == "gps":
        z = np.concatenate([_array(m, "position_ned", (3,)), _array(m, "velocity_ned", (3,))])
        r = np.zeros((6, 6))
        r[:3, :3] = _covariance(m, "cov_position", 3, cfg.min_fix_sigma_m)
        r[3:, 3:] = _covariance(m, "cov_velocity", 3, 1e-4)
        return Checked(kind, t, z, r)
    if kind == "baro":
        z, sigma = _array(m, "height_m", ()), _array(m, "sigma_m", ())
        if sigma <= 0:
            raise Rejected(BAD_COVARIANCE, f"BaroSample.sigma_m: expected > 0, got {float(sigma)}")
        return Checked(kind, t, z.reshape(1), np.array([[float(sigma) ** 2]]))
    z, sigma = _array(m, "yaw_rad", ()), _array(m, "sigma_rad", ())
    if sigma <= 0:
        raise Rejected(BAD_COVARIANCE, f"HeadingSample.sigma_rad: expected > 0, got {float(sigma)}")
    return Checked(kind, t, np.array([float(wrap_angle(float(z)))]), np.array([[float(sigma) ** 2]]))


def heading_jacobian(c_nb: np.ndarray) -> np.ndarray:
    """d yaw / d theta for the NED left attitude error theta (row of 3)."""
    d = c_nb[0, 0] ** 2 + c_nb[1, 0] ** 2
    return np.array([-c_nb[0, 0] * c_nb[2, 0] / d, -c_nb[1, 0] * c_nb[2, 0] / d, 1.0])


def predicted_value(kind: str, s: NominalState, dim: int = 3) -> np.ndarray:
    """What the measurement of `kind` (of `dim` values) would read in state `s`; compass
    bias excluded (see `innovation`)."""
    if kind == "fix":
        return s.p.copy() if dim == 3 else np.append(s.p, yaw_of(s.c_nb))
    if kind == "gps":
        return np.concatenate([s.p, s.v])
    if kind == "baro":
        return np.array([-s.p[2]])
    return np.array([yaw_of(s.c_nb)])


# Indices of the sensor biases in the augmented (17-state) covariance: STATE_ORDER, then the
# barometer bias (m), then the compass bias (rad).
BARO_BIAS = 15
HEADING_BIAS = 16
N_AUGMENTED = 17


def innovation(m: Checked, s: NominalState, p: np.ndarray, biases: Sequence[float] = (0.0, 0.0)) -> Innovation:
    """Residual z - h(s), Jacobian H (dim x n), R, S = H P H' + R and NIS.

    `p` is the 15x15 STATE_ORDER covariance or the augmented 17x17 one; with the latter a baro
    reads -down + the barometer bias and a compass yaw + the compass bias (`biases`), with a 1
    in the bias column of H. A fix's heading (`Checked.has_yaw`) is the true yaw: no bias."""
    dim = m.z.shape[0]
    h = np.zeros((dim, p.shape[0]))
    y = m.z - predicted_value(m.kind, s, dim)
    augmented = p.shape[0] >= N_AUGMENTED
    if m.kind in ("fix", "gps"):
        h[0:3, POS] = np.eye(3)
        if m.kind == "gps":
            h[3:6, VEL] = np.eye(3)
    elif m.kind == "baro":
        h[0, 2] = -1.0
        if augmented:
            h[0, BARO_BIAS] = 1.0
            y = y - float(biases[0])
    else:
        if augmented:
            h[0, HEADING_BIAS] = 1.0
            y = y - float(biases[1])
    if m.kind == "heading" or m.has_yaw:
        row = dim - 1
        if abs(s.c_nb[2, 0]) > np.sin(np.radians(85.0)):
            raise Rejected(GEOMETRY, f"{m.kind} at t={m.t}: heading is undefined at pitch beyond 85 deg")
        h[row, ATT] = heading_jacobian(s.c_nb)
        y[row] = float(wrap_angle(y[row]))
    s_mat = h @ p @ h.T + m.r
    nis = float(y @ np.linalg.solve(s_mat, y))
    return Innovation(m.kind, m.t, y, h, m.r, s_mat, nis)


@lru_cache(maxsize=64)
def gate_threshold(probability: float, dof: int) -> float:
    return float(chi2.ppf(probability, dof))
