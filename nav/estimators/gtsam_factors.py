"""GTSAM building blocks: IMU params from `ImuNoise`, the Pose3-tangent <-> NED error-state
map, and the altitude (baro, with its bias) and heading factors (CustomFactor, analytic Jacobians).

GTSAM perturbs a Pose3 on the right, in body axes, rotation first: T' = T Exp([d_rot, d_trans]),
so to first order the NED position error is R d_trans and the NED attitude error (our left
perturbation, C_true = Exp(d_theta) C) is R d_rot. Velocity is a nav-frame Vector3 and the
bias vector is [accel, gyro], both additive like ours.
"""

from __future__ import annotations

import math

import gtsam
import numpy as np

from orthonav.nav.estimators.base import EstimatorConfig
from orthonav.nav.estimators.measurements import heading_jacobian
from orthonav.nav.estimators.strapdown import ATT, BA, BG, POS, VEL, NominalState, yaw_of


def preintegration_params(cfg: EstimatorConfig, integration_sigma: float) -> gtsam.PreintegrationCombinedParams:
    """CombinedImuFactor parameters from the one `ImuNoise` definition.

    Kalibr densities squared are continuous-time covariances, which is what GTSAM's
    set*Covariance expect; MakeSharedD puts gravity at +z (NED down); measuredAcc is the
    specific force f = a - g in body axes, exactly our ImuSample.specific_force."""
    nz = cfg.imu
    p = gtsam.PreintegrationCombinedParams.MakeSharedD(cfg.gravity_mps2)
    i3 = np.eye(3)
    p.setAccelerometerCovariance(i3 * nz.accelerometer_noise_density**2)
    p.setGyroscopeCovariance(i3 * nz.gyroscope_noise_density**2)
    p.setBiasAccCovariance(i3 * nz.accelerometer_random_walk**2)
    p.setBiasOmegaCovariance(i3 * nz.gyroscope_random_walk**2)
    p.setIntegrationCovariance(i3 * integration_sigma**2)
    if any(cfg.earth_rate_ned):
        p.setOmegaCoriolis(np.array(cfg.earth_rate_ned))
    return p


def tangent_to_ned(r_nb: np.ndarray) -> np.ndarray:
    """M with dx_ours = M dx_gtsam, dx_gtsam = [d_rot_b, d_trans_b, dv, dba, dbg] (keys X, V, B)."""
    m = np.zeros((15, 15))
    m[POS, 3:6] = r_nb
    m[VEL, 6:9] = np.eye(3)
    m[ATT, 0:3] = r_nb
    m[BA, 9:12] = np.eye(3)
    m[BG, 12:15] = np.eye(3)
    return m


def cov_to_ned(p_gtsam: np.ndarray, r_nb: np.ndarray) -> np.ndarray:
    """15x15, or 16x16 with the (frame-free) barometer bias appended."""
    m = np.eye(p_gtsam.shape[0])
    m[:15, :15] = tangent_to_ned(r_nb)
    return m @ p_gtsam @ m.T


def cov_to_gtsam(p_ned: np.ndarray, r_nb: np.ndarray) -> np.ndarray:
    m = tangent_to_ned(r_nb)  # orthogonal: inverse is the transpose
    return m.T @ p_ned @ m


def nominal(pose: gtsam.Pose3, vel: np.ndarray, bias: gtsam.imuBias.ConstantBias) -> NominalState:
    return NominalState(np.array(pose.translation(), float), np.array(vel, float), np.array(pose.rotation().matrix()),
                        np.array(bias.accelerometer(), float), np.array(bias.gyroscope(), float))


def robust(base: gtsam.noiseModel.Base, kernel: str, k: float) -> gtsam.noiseModel.Base:
    if kernel == "huber":
        return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(k), base)
    if kernel == "cauchy":
        return gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Cauchy.Create(k), base)
    return base


def altitude_factor(key_x: int, key_v: int, key_b: int, target: float, lead_s: float,
                    noise: gtsam.noiseModel.Base) -> gtsam.CustomFactor:
    """Baro height (-down + bias) `lead_s` seconds before the keyframe (X, V, baro bias b, a
    1-vector): -t_z + v_z * lead_s + b = target.

    Baro samples averaged over a keyframe interval refer to their mean time, not to the
    keyframe; carrying them there with the keyframe's own vertical velocity keeps the
    velocity-error coupling that a per-sample filter update would have (without it the
    transported mean is biased by v_d error x lead, comparable to the averaged noise)."""

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians) -> np.ndarray:
        pose = values.atPose3(this.keys()[0])
        vel = values.atVector(this.keys()[1])
        bias = values.atVector(this.keys()[2])
        if jacobians is not None:
            jx = np.zeros((1, 6))
            jx[0, 3:6] = -pose.rotation().matrix()[2, :]
            jacobians[0] = jx
            jacobians[1] = np.array([[0.0, 0.0, lead_s]])
            jacobians[2] = np.ones((1, 1))
        return np.array([-pose.translation()[2] + vel[2] * lead_s + bias[0] - target])

    return gtsam.CustomFactor(noise, [key_x, key_v, key_b], error)


def heading_factor(key: int, yaw_rad: float, noise: gtsam.noiseModel.Base, bias_key: int | None = None) -> gtsam.CustomFactor:
    """Yaw of the body x-axis of pose `key` (+ the compass bias at `bias_key`, a 1-vector,
    when given: a compass reading; without: a heading free of it, the camera's). A yaw-only
    residual (not a Rot3 prior with loose roll/pitch, which mixes axes away from level flight)."""

    def error(this: gtsam.CustomFactor, values: gtsam.Values, jacobians) -> np.ndarray:
        pose = values.atPose3(this.keys()[0])
        r = pose.rotation().matrix()
        if jacobians is not None:
            jac = np.zeros((1, 6))
            jac[0, 0:3] = heading_jacobian(r) @ r
            jacobians[0] = jac
            if bias_key is not None:
                jacobians[1] = np.ones((1, 1))
        e = yaw_of(r) - yaw_rad
        if bias_key is not None:
            e += float(values.atVector(this.keys()[1])[0])
        return np.array([math.remainder(e, 2.0 * math.pi)])

    return gtsam.CustomFactor(noise, [key] if bias_key is None else [key, bias_key], error)
