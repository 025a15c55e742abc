"""Strapdown mechanization and its error-state model in the local NED frame.

The nav frame is the scenario's local NED tangent frame treated as non-rotating unless an
Earth rate is configured (`earth_rate_ned`): our gyros measure inertial rates, so over a few
minutes the 7.3e-5 rad/s Earth rate is a small, bias-like error that the gyro-bias states
absorb. With a non-zero `earth_rate_ned` the mechanization subtracts it from the gyro and
adds the Coriolis term, exactly like GTSAM's `omegaCoriolis` (centripetal terms are left in
gravity). The discretization matches GTSAM's preintegration (rotation at the start of the
step for the velocity/position increments) so both estimators integrate the same way.

Error state (`nav.messages.STATE_ORDER`): dp = p_true - p, dv = v_true - v, attitude error
d_theta with C_true = Exp(d_theta) C (left perturbation, NED), dba, dbg (true - estimate).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from orthonav.nav.imu_model import ImuNoise

POS, VEL, ATT, BA, BG = slice(0, 3), slice(3, 6), slice(6, 9), slice(9, 12), slice(12, 15)


def skew(v: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def so3_exp(phi: np.ndarray) -> np.ndarray:
    """Rotation matrix of a rotation vector (Rodrigues; series near zero)."""
    angle2 = float(phi @ phi)
    k = skew(phi)
    if angle2 < 1e-12:
        return np.eye(3) + k + 0.5 * (k @ k)
    angle = np.sqrt(angle2)
    return np.eye(3) + (np.sin(angle) / angle) * k + ((1.0 - np.cos(angle)) / angle2) * (k @ k)


def so3_log(c: np.ndarray) -> np.ndarray:
    """Rotation vector of a rotation matrix (angles below pi)."""
    cos_a = np.clip((np.trace(c) - 1.0) / 2.0, -1.0, 1.0)
    angle = np.arccos(cos_a)
    w = np.array([c[2, 1] - c[1, 2], c[0, 2] - c[2, 0], c[1, 0] - c[0, 1]])
    if angle < 1e-6:
        return 0.5 * w
    return w * (angle / (2.0 * np.sin(angle)))


def orthonormalize(c: np.ndarray) -> np.ndarray:
    """Nearest rotation matrix (SVD), to remove rounding drift after many small steps."""
    u, _, vt = np.linalg.svd(c)
    r = u @ vt
    if np.linalg.det(r) < 0:
        u[:, -1] *= -1
        r = u @ vt
    return r


def yaw_of(c: np.ndarray) -> float:
    """Heading of the body x-axis (rad, from north toward east)."""
    return float(np.arctan2(c[1, 0], c[0, 0]))


@dataclass
class NominalState:
    """The estimate the error state is defined around. `c_nb` is the body->NED DCM."""

    p: np.ndarray
    v: np.ndarray
    c_nb: np.ndarray
    ba: np.ndarray
    bg: np.ndarray

    def copy(self) -> NominalState:
        return NominalState(self.p.copy(), self.v.copy(), self.c_nb.copy(), self.ba.copy(), self.bg.copy())

    def inject(self, dx: np.ndarray) -> None:
        """Apply an error-state correction (true = estimate + dx, attitude on the left)."""
        self.p = self.p + dx[POS]
        self.v = self.v + dx[VEL]
        self.c_nb = so3_exp(dx[ATT]) @ self.c_nb
        self.ba = self.ba + dx[BA]
        self.bg = self.bg + dx[BG]


class Mechanization:
    """Constants of the mechanization: gravity in NED and the nav-frame rotation rate."""

    def __init__(self, gravity_ned: np.ndarray, earth_rate_ned: np.ndarray) -> None:
        self.gravity_ned = np.asarray(gravity_ned, float)
        self.earth_rate_ned = np.asarray(earth_rate_ned, float)
        self._rotating = bool(np.any(self.earth_rate_ned))
        self._q_cache: dict[tuple[float, int], np.ndarray] = {}

    def step(self, s: NominalState, f_meas: np.ndarray, w_meas: np.ndarray, dt: float) -> None:
        """Propagate `s` in place over dt with one constant IMU sample."""
        f = f_meas - s.ba
        w = w_meas - s.bg
        a = s.c_nb @ f + self.gravity_ned
        if self._rotating:
            w = w - s.c_nb.T @ self.earth_rate_ned
            a = a - 2.0 * np.cross(self.earth_rate_ned, s.v)
        s.p = s.p + s.v * dt + 0.5 * a * dt * dt
        s.v = s.v + a * dt
        s.c_nb = s.c_nb @ so3_exp(w * dt)

    def transition(self, s: NominalState, f: np.ndarray, dt: float, noise: ImuNoise) -> tuple[np.ndarray, np.ndarray]:
        """Second-order error-state transition F = I + A dt + A² dt²/2 and process noise Q over
        dt (state at the start of the step, `f` bias-corrected). Kalibr densities squared are
        the continuous-time spectral densities."""
        c = s.c_nb
        fx = skew(c @ f)
        if self._rotating:
            a = np.zeros((15, 15))
            a[POS, VEL] = np.eye(3)
            a[VEL, ATT] = -fx
            a[VEL, BA] = -c
            a[ATT, BG] = -c
            a[VEL, VEL] = -2.0 * skew(self.earth_rate_ned)
            a[ATT, ATT] = -skew(self.earth_rate_ned)
            big_f = np.eye(15) + a * dt + 0.5 * (a @ a) * dt * dt
        else:  # A² has three non-zero blocks; fill F directly (the 200 Hz hot path)
            big_f = np.eye(15)
            h = 0.5 * dt * dt
            big_f[POS, VEL] = np.eye(3) * dt
            big_f[POS, ATT] = -fx * h
            big_f[POS, BA] = -c * h
            big_f[VEL, ATT] = -fx * dt
            big_f[VEL, BA] = -c * dt
            big_f[VEL, BG] = (fx @ c) * h
            big_f[ATT, BG] = -c * dt
        return big_f, self._process_noise(dt, noise)

    def _process_noise(self, dt: float, noise: ImuNoise) -> np.ndarray:
        key = (round(dt, 12), id(noise))
        q = self._q_cache.get(key)
        if q is None:
            qa = noise.accelerometer_noise_density**2
            qg = noise.gyroscope_noise_density**2
            q = np.zeros((15, 15))
            i3 = np.eye(3)
            # Velocity random walk integrated once more into position (dt^3/3, dt^2/2 terms).
            q[POS, POS] = i3 * qa * dt**3 / 3.0
            q[POS, VEL] = q[VEL, POS] = i3 * qa * dt**2 / 2.0
            q[VEL, VEL] = i3 * qa * dt
            q[ATT, ATT] = i3 * qg * dt
            q[BA, BA] = i3 * noise.accelerometer_random_walk**2 * dt
            q[BG, BG] = i3 * noise.gyroscope_random_walk**2 * dt
            if len(self._q_cache) > 256:
                self._q_cache.clear()
            self._q_cache[key] = q
        return q


EARTH_RATE_RPS = 7.292115e-5  # WGS84


def earth_rate_ned(lat_deg: float) -> tuple[float, float, float]:
    """Earth rotation rate in a local NED frame at geodetic latitude `lat_deg` (rad/s), for
    `EstimatorConfig.earth_rate_ned` when the gyros are inertial (the simulator's are)."""
    lat = np.radians(float(lat_deg))
    return (float(EARTH_RATE_RPS * np.cos(lat)), 0.0, float(-EARTH_RATE_RPS * np.sin(lat)))
