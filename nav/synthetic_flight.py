"""Analytic flights with exact closed-form truth, and the measurements a perfect or noisy sensor
suite would give: the estimators' tests and the fusion benchmark fly them (no JSBSim needed).

The trajectory is smooth by construction (position a sum of sinusoids over a cruise, yaw
along the horizontal velocity, roll/pitch sinusoids), so velocity, acceleration, attitude and
body rates are exact closed forms; specific force f = C_bn (a - g), g = (0, 0, +g) in NED.
The nav frame is taken as inertial (no Earth rate), matching the estimators' default; the
gyro therefore measures the rates relative to NED.

IMU samples follow the simulator's convention (value at t, covering (t - dt, t]) but are
evaluated at the interval midpoint, which is what an averaging IMU reports.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from orthonav.nav.imu_model import ImuNoise
from orthonav.nav.messages import AbsoluteFix, BaroSample, GpsFix, HeadingSample, ImuSample
from orthonav.nav.rotation import quat_from_euler, quat_to_dcm

G = 9.80665


@dataclass(frozen=True)
class Flight:
    """p(t) = p0 + v0 t + sum A_i sin(w_i t + phi_i) per axis; roll/pitch sinusoids."""

    p0: tuple = (0.0, 0.0, -120.0)
    v0: tuple = (14.0, 6.0, 0.0)
    amp: tuple = ((40.0, 0.0, 0.0), (0.0, 55.0, 0.0), (0.0, 0.0, 6.0))  # (n, e, d) of each term
    omega: tuple = (0.11, 0.07, 0.19)
    phase: tuple = (0.0, 0.5, 1.0)
    roll_amp: float = 0.25
    roll_w: float = 0.13
    pitch_amp: float = 0.05
    pitch_w: float = 0.23
    extra: dict = field(default_factory=dict)

    def _terms(self, t: np.ndarray, order: int) -> np.ndarray:
        t = np.atleast_1d(np.asarray(t, float))
        out = np.zeros((len(t), 3))
        for a, w, ph in zip(self.amp, self.omega, self.phase):
            arg = w * t[:, None] + ph
            a = np.asarray(a)[None, :]
            if order == 0:
                out += a * np.sin(arg)
            elif order == 1:
                out += a * w * np.cos(arg)
            else:
                out += -a * w * w * np.sin(arg)
        return out

    def position(self, t) -> np.ndarray:
        t = np.atleast_1d(np.asarray(t, float))
        return np.asarray(self.p0)[None, :] + np.asarray(self.v0)[None, :] * t[:, None] + self._terms(t, 0)

    def velocity(self, t) -> np.ndarray:
        return np.asarray(self.v0)[None, :] + self._terms(t, 1)

    def acceleration(self, t) -> np.ndarray:
        return self._terms(t, 2)

    def euler(self, t) -> tuple[np.ndarray, np.ndarray]:
        """(N, 3) roll, pitch, yaw and their time derivatives."""
        t = np.atleast_1d(np.asarray(t, float))
        v, a = self.velocity(t), self.acceleration(t)
        yaw = np.arctan2(v[:, 1], v[:, 0])
        yaw_rate = (v[:, 0] * a[:, 1] - v[:, 1] * a[:, 0]) / (v[:, 0] ** 2 + v[:, 1] ** 2)
        roll = self.roll_amp * np.sin(self.roll_w * t)
        pitch = self.pitch_amp * np.sin(self.pitch_w * t)
        rates = np.stack([self.roll_amp * self.roll_w * np.cos(self.roll_w * t),
                          self.pitch_amp * self.pitch_w * np.cos(self.pitch_w * t), yaw_rate], axis=1)
        return np.stack([roll, pitch, yaw], axis=1), rates

    def attitude(self, t) -> np.ndarray:
        e, _ = self.euler(t)
        return quat_from_euler(e[:, 0], e[:, 1], e[:, 2])

    def body_rate(self, t) -> np.ndarray:
        e, d = self.euler(t)
        r, p = e[:, 0], e[:, 1]
        return np.stack([d[:, 0] - d[:, 2] * np.sin(p),
                         d[:, 1] * np.cos(r) + d[:, 2] * np.cos(p) * np.sin(r),
                         -d[:, 1] * np.sin(r) + d[:, 2] * np.cos(p) * np.cos(r)], axis=1)

    def specific_force(self, t, g: float = G) -> np.ndarray:
        c = quat_to_dcm(self.attitude(t))
        return np.einsum("nji,nj->ni", c, self.acceleration(t) - np.array([0.0, 0.0, g]))


@dataclass
class ImuTruth:
    """True sensor biases at each IMU sample (for checking bias estimates)."""

    t: np.ndarray
    accel_bias: np.ndarray
    gyro_bias: np.ndarray


def imu_samples(flight: Flight, t0: float, t1: float, rate: float, noise: ImuNoise | None = None,
                rng: np.random.Generator | None = None) -> tuple[list[ImuSample], ImuTruth]:
    """IMU samples on (t0, t1] at `rate`; noise (white + random walk + turn-on bias) as in sim."""
    dt = 1.0 / rate
    n = int(round((t1 - t0) * rate))
    t = t0 + dt * np.arange(1, n + 1)
    mid = t - dt / 2
    f, w = flight.specific_force(mid), flight.body_rate(mid)
    ba, bg = np.zeros((n, 3)), np.zeros((n, 3))
    if noise is not None:
        z = rng.standard_normal((n, 12))
        b0a = rng.standard_normal(3) * noise.accelerometer_bias_sigma
        b0g = rng.standard_normal(3) * noise.gyroscope_bias_sigma
        ba = b0a + np.cumsum(z[:, 6:9] * noise.accel_bias_step_sigma(rate), axis=0)
        bg = b0g + np.cumsum(z[:, 9:12] * noise.gyro_bias_step_sigma(rate), axis=0)
        f = f + ba + z[:, 0:3] * noise.accel_sigma(rate)
        w = w + bg + z[:, 3:6] * noise.gyro_sigma(rate)
    samples = [ImuSample(float(t[i]), f[i], w[i], dt) for i in range(n)]
    return samples, ImuTruth(t, ba, bg)


def fixes(flight: Flight, times: np.ndarray, sigma: float, rng: np.random.Generator, latency: float = 0.0,
          outlier_fraction: float = 0.0, outlier_range: tuple[float, float] = (100.0, 500.0),
          yaw_sigma: float = 0.0, prior_yaw_sigma: float = 0.0) -> list[AbsoluteFix]:
    """Absolute fixes with isotropic sigma; a fraction replaced by gross horizontal outliers.
    `yaw_sigma` > 0: each carries the true heading plus noise of that sigma (a camera's)."""
    times = np.asarray(times, float)
    truth = flight.position(times)
    z = truth + rng.standard_normal(truth.shape) * sigma
    bad = rng.random(len(times)) < outlier_fraction
    ang = rng.uniform(0, 2 * np.pi, len(times))
    dist = rng.uniform(*outlier_range, len(times))
    z[bad, 0] += dist[bad] * np.cos(ang[bad])
    z[bad, 1] += dist[bad] * np.sin(ang[bad])
    cov = np.eye(3) * sigma**2
    yaw = flight.euler(times)[0][:, 2] + rng.standard_normal(len(times)) * yaw_sigma if yaw_sigma > 0 else np.zeros(len(times))
    yaw = (yaw + np.pi) % (2 * np.pi) - np.pi
    return [AbsoluteFix(float(ti), z[i], cov, float(ti + latency), source="synthetic", yaw_rad=float(yaw[i]),
                        yaw_sigma_rad=yaw_sigma, prior_yaw_sigma_rad=prior_yaw_sigma) for i, ti in enumerate(times)]


def gps_fixes(flight: Flight, times: np.ndarray, sigma: float, sigma_v: float, rng: np.random.Generator) -> list[GpsFix]:
    times = np.asarray(times, float)
    p = flight.position(times) + rng.standard_normal((len(times), 3)) * sigma
    v = flight.velocity(times) + rng.standard_normal((len(times), 3)) * sigma_v
    return [GpsFix(float(ti), p[i], v[i], np.eye(3) * sigma**2, np.eye(3) * sigma_v**2) for i, ti in enumerate(times)]


def baro_samples(flight: Flight, times: np.ndarray, sigma: float, rng: np.random.Generator) -> list[BaroSample]:
    times = np.asarray(times, float)
    h = -flight.position(times)[:, 2] + rng.standard_normal(len(times)) * sigma
    return [BaroSample(float(ti), float(h[i]), sigma) for i, ti in enumerate(times)]


def heading_samples(flight: Flight, times: np.ndarray, sigma: float, rng: np.random.Generator,
                    bias=0.0) -> list[HeadingSample]:
    """Compass readings: true yaw + `bias` (rad; a number, or a function of time) + noise."""
    times = np.asarray(times, float)
    offset = bias(times) if callable(bias) else bias
    yaw = flight.euler(times)[0][:, 2] + offset + rng.standard_normal(len(times)) * sigma
    yaw = (yaw + np.pi) % (2 * np.pi) - np.pi
    return [HeadingSample(float(ti), float(yaw[i]), sigma) for i, ti in enumerate(times)]


def arrival_time(m) -> float:
    return float(getattr(m, "t_arrival", m.t))


@dataclass
class RunResult:
    t: np.ndarray
    position: np.ndarray
    covariance: np.ndarray
    truth: np.ndarray
    status: list
    estimates: list


def run(estimator, imu: list[ImuSample], others: list, flight: Flight, eval_every: int) -> RunResult:
    """Push everything in arrival order; evaluate the head estimate every `eval_every` IMU samples."""
    events = sorted([(s.t, 0, i, s) for i, s in enumerate(imu)] + [(arrival_time(m), 1, i, m) for i, m in enumerate(others)],
                    key=lambda e: (e[0], e[1], e[2]))
    ts, ests = [], []
    n_imu = 0
    for _, is_meas, _, m in events:
        estimator.push(m)
        if not is_meas:
            n_imu += 1
            if n_imu % eval_every == 0:
                ests.append(estimator.estimate(m.t))
                ts.append(m.t)
    t = np.array(ts)
    return RunResult(t, np.array([e.position_ned for e in ests]), np.array([e.covariance for e in ests]),
                     flight.position(t), [e.status for e in ests], ests)


def drawn_prior(flight: Flight, rng: np.random.Generator, pos_sigma: float = 5.0, vel_sigma: float = 0.5,
                att_sigma: tuple = (0.005, 0.005, 0.03), t: float = 0.0):
    """A PriorInit whose error is drawn from its own stated covariance (needed for NEES)."""
    from orthonav.nav.estimators.base import PriorInit
    from orthonav.nav.rotation import quat_multiply, rotvec_to_quat

    att_sigma = np.asarray(att_sigma, float)
    yaw = flight.euler(t)[0][0, 2]
    rz = np.array([[np.cos(yaw), -np.sin(yaw), 0.0], [np.sin(yaw), np.cos(yaw), 0.0], [0.0, 0.0, 1.0]])
    d_theta = rz @ (rng.standard_normal(3) * att_sigma)
    q = quat_multiply(rotvec_to_quat(-d_theta), flight.attitude(t)[0])  # estimate = Exp(-d) truth
    return PriorInit(flight.position(t)[0] + rng.standard_normal(3) * pos_sigma,
                     flight.velocity(t)[0] + rng.standard_normal(3) * vel_sigma, q, pos_sigma, vel_sigma, att_sigma, t=t)


def fix_scenario(make_estimator, seed: int, noise: ImuNoise, duration: float = 60.0, imu_rate: float = 100.0,
                 fix_sigma: float = 3.0, fix_latency: float = 0.2, outlier_fraction: float = 0.0, aux: bool = True,
                 flight: Flight | None = None):
    """One run: drawn prior, noisy IMU, 1 Hz fixes (+20 Hz baro, 10 Hz heading); head estimate
    evaluated once a second. `make_estimator(prior) -> Estimator`."""
    flight = flight or Flight()
    rng = np.random.default_rng(seed)
    imu, _ = imu_samples(flight, 0.0, duration, imu_rate, noise, rng)
    est = make_estimator(drawn_prior(flight, rng))
    meas = fixes(flight, np.arange(1.0, duration, 1.0), fix_sigma, rng, latency=fix_latency,
                 outlier_fraction=outlier_fraction)
    if aux:
        meas += baro_samples(flight, np.arange(0.05, duration, 0.05), 1.0, rng)
        meas += heading_samples(flight, np.arange(0.1, duration, 0.1), 0.05, rng)
    return run(est, imu, meas, flight, int(imu_rate)), est
