"""Initial states: from a stated prior, or aligned from the first GPS fixes.

Both produce an `InitialState` (time, nominal state, 15x15 covariance in STATE_ORDER) that
every estimator starts from, so GTSAM and the EKF begin from the same numbers.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy.optimize import least_squares

from orthonav.nav.estimators.base import EstimatorConfig, GpsInit, PriorInit
from orthonav.nav.estimators.measurements import Checked
from orthonav.nav.estimators.strapdown import ATT, BA, BG, POS, VEL, NominalState
from orthonav.nav.rotation import quat_from_euler, quat_to_dcm


@dataclass
class InitialState:
    """Time, nominal state, 15x15 covariance (STATE_ORDER) and the sensor biases to start from:
    (barometer m, compass rad), their sigmas None for the configured priors
    (EstimatorConfig.baro_bias_sigma_m, heading_bias_sigma_rad); a restart carries both over."""

    t: float
    state: NominalState
    cov: np.ndarray
    sensor_biases: np.ndarray = field(default_factory=lambda: np.zeros(2))
    sensor_bias_sigmas: np.ndarray | None = None

    def bias_prior(self, cfg: EstimatorConfig) -> tuple[np.ndarray, np.ndarray]:
        """The (barometer, compass) bias prior: means and 1σ."""
        sigmas = self.sensor_bias_sigmas
        if sigmas is None:
            sigmas = np.array([cfg.baro_bias_sigma_m, cfg.heading_bias_sigma_rad])
        return np.asarray(self.sensor_biases, float).copy(), np.asarray(sigmas, float).copy()


def _rz(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def attitude_covariance(yaw: float, sigmas: np.ndarray) -> np.ndarray:
    """NED attitude-error covariance of (roll, pitch, yaw) sigmas: roll/pitch errors about the
    heading-aligned horizontal axes, yaw about down."""
    rz = _rz(yaw)
    return rz @ np.diag(np.asarray(sigmas, float) ** 2) @ rz.T


def _bias_block(cov: np.ndarray, cfg: EstimatorConfig) -> None:
    sa, sg = cfg.bias_sigmas()
    cov[BA, BA] = np.eye(3) * sa**2
    cov[BG, BG] = np.eye(3) * sg**2


def from_prior(prior: PriorInit, t: float, cfg: EstimatorConfig) -> InitialState:
    c = quat_to_dcm(prior.attitude)
    cov = np.zeros((15, 15))
    cov[POS, POS] = np.diag(prior.position_sigma_m**2)
    cov[VEL, VEL] = np.diag(prior.velocity_sigma_mps**2)
    cov[ATT, ATT] = attitude_covariance(float(np.arctan2(c[1, 0], c[0, 0])), prior.attitude_sigma_rad)
    _bias_block(cov, cfg)
    state = NominalState(prior.position_ned.copy(), prior.velocity_ned.copy(), c, prior.accel_bias.copy(),
                         prior.gyro_bias.copy())
    return InitialState(t, state, cov)


def level(f_body: np.ndarray, f_ned: np.ndarray, yaw: float) -> tuple[float, float]:
    """Roll and pitch that rotate the body specific force onto the expected NED one at `yaw`
    (plain leveling when f_ned is -g; with the GPS acceleration it also holds in turns)."""
    roll0 = float(np.arctan2(-f_body[1], -f_body[2]))
    pitch0 = float(np.arctan2(f_body[0], np.hypot(f_body[1], f_body[2])))
    fb, fn = f_body / np.linalg.norm(f_body), f_ned / np.linalg.norm(f_ned)

    def residual(x: np.ndarray) -> np.ndarray:
        return quat_to_dcm(quat_from_euler(x[0], x[1], yaw)) @ fb - fn

    sol = least_squares(residual, np.array([roll0, pitch0]), bounds=([-np.pi, -np.pi / 2], [np.pi, np.pi / 2]))
    return float(sol.x[0]), float(sol.x[1])


class GpsAligner:
    """Collects GPS fixes, heading and the specific force between them until an initial
    state can be formed (see `GpsInit`)."""

    def __init__(self, policy: GpsInit, cfg: EstimatorConfig) -> None:
        self.policy = policy
        self.cfg = cfg
        self.fixes: list[Checked] = []
        self.heading: Checked | None = None
        self._f_integral = np.zeros(3)
        self._f_time = 0.0

    def waiting_for(self) -> str:
        n = len(self.fixes)
        if n < self.policy.min_fixes:
            return f"waiting for GPS fixes ({n}/{self.policy.min_fixes})"
        return "waiting for a heading (HeadingSample, or GPS course at speed)"

    def add(self, m: Checked) -> bool:
        """Take a measurement; False if initialization has no use for it."""
        if m.kind == "gps":
            self.fixes.append(m)
            return True
        if m.kind == "heading":
            self.heading = m
            return True
        return False

    def add_imu(self, t0: float, t1: float, f: np.ndarray) -> None:
        if self.fixes and t1 > self.fixes[0].t:
            dt = t1 - max(t0, self.fixes[0].t)
            self._f_integral += f * dt
            self._f_time += dt

    def initial_state(self) -> InitialState | None:
        p = self.policy
        if len(self.fixes) < p.min_fixes or self.fixes[-1].t - self.fixes[0].t < max(p.min_span_s, 1e-3):
            return None
        if self._f_time <= 0:
            return None
        first, last = self.fixes[0], self.fixes[-1]
        vel = last.z[3:]
        cov = np.zeros((15, 15))
        if self.heading is not None:  # the compass: its noise and its bias prior (zero mean)
            yaw = float(self.heading.z[0])
            yaw_sigma = float(np.hypot(np.sqrt(self.heading.r[0, 0]), self.cfg.heading_bias_sigma_rad))
        elif np.hypot(vel[0], vel[1]) >= p.min_course_speed_mps:
            yaw, yaw_sigma = float(np.arctan2(vel[1], vel[0])), p.course_yaw_sigma_rad
        else:
            return None
        accel = (last.z[3:] - first.z[3:]) / (last.t - first.t)
        f_ned = accel - np.array([0.0, 0.0, self.cfg.gravity_mps2])
        roll, pitch = level(self._f_integral / self._f_time, f_ned, yaw)
        cov[POS, POS] = last.r[:3, :3]
        cov[VEL, VEL] = last.r[3:, 3:]
        cov[ATT, ATT] = attitude_covariance(yaw, np.array([p.roll_pitch_sigma_rad, p.roll_pitch_sigma_rad, yaw_sigma]))
        _bias_block(cov, self.cfg)
        state = NominalState(last.z[:3].copy(), vel.copy(), quat_to_dcm(quat_from_euler(roll, pitch, yaw)),
                             np.zeros(3), np.zeros(3))
        return InitialState(last.t, state, cov)
