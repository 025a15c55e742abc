"""Initialization from GPS before a denial window, then status and the relocalization flag
while fixes are missing."""

import numpy as np
import pytest

from orthonav.nav.estimators.base import EstimatorConfig, GpsInit
from orthonav.nav.estimators.ekf import EkfEstimator
from orthonav.nav.estimators.gtsam_estimator import GtsamEstimator
from orthonav.nav.imu_model import imu_preset
from orthonav.nav.messages import EstimatorStatus
from orthonav.nav.rotation import euler_from_quat, wrap_angle
from orthonav.nav.synthetic_flight import Flight, gps_fixes, heading_samples, imu_samples, run

ESTIMATORS = {"gtsam": GtsamEstimator, "ekf": EkfEstimator}


@pytest.mark.parametrize("heading", [True, False], ids=["heading-sensor", "gps-course"])
@pytest.mark.parametrize("name", ESTIMATORS)
def test_gps_initialization_then_denial(name, heading):
    flight, noise, rng = Flight(), imu_preset("industrial"), np.random.default_rng(5)
    imu, _ = imu_samples(flight, 0.0, 60.0, 100.0, noise, rng)
    meas = gps_fixes(flight, np.arange(0.2, 30.0, 0.2), 2.0, 0.1, rng)  # GPS until t = 30 s, then denied
    if heading:
        meas += heading_samples(flight, np.arange(0.1, 60.0, 0.1), 0.05, rng)
    # The compass stated as calibrated (bias prior 0.3 deg): its yaw is then absolute.
    cfg = EstimatorConfig(imu=noise, init=GpsInit(), max_latency_s=0.1, fix_timeout_s=10.0,
                          max_horizontal_sigma_m=30.0, heading_bias_sigma_rad=0.005)
    est = ESTIMATORS[name](cfg)
    r = run(est, imu, meas, flight, 100)
    assert r.status[0] == EstimatorStatus.FAILED and "not initialized" in r.estimates[0].reason
    assert est.initialized
    first = next(i for i, s in enumerate(r.status) if s != EstimatorStatus.FAILED)
    assert r.t[first] <= 2.0  # three fixes spanning >= 1 s
    err = np.linalg.norm(r.position - r.truth, axis=1)
    d_euler = euler_from_quat(np.array([e.attitude for e in r.estimates])) - flight.euler(r.t)[0]
    d_yaw = np.abs(wrap_angle(d_euler[:, 2]))
    yaw_sigma = np.sqrt(r.covariance[:, 8, 8])
    gps_on = (r.t >= 10.0) & (r.t <= 30.0)
    assert err[gps_on].max() < 3.0
    assert np.abs(d_euler[gps_on, :2]).max() < 0.01  # tilt from leveling + GPS acceleration
    # Yaw: from the compass, or from the course (0.2 rad prior), which GPS-only makes only
    # weakly observable on this gentle trajectory: then the check is that it is consistent.
    assert np.all(d_yaw[gps_on] < 3.0 * yaw_sigma[gps_on] + 0.005)
    assert d_yaw[gps_on].max() < (0.02 if heading else 0.15)
    assert all(s == EstimatorStatus.HEALTHY for s, keep in zip(r.status, gps_on) if keep)
    # Denied from 30 s: after the 10 s timeout the estimate is degraded and asks to relocalize.
    late = r.estimates[-1]
    assert late.status == EstimatorStatus.DEGRADED and "no absolute fix accepted" in late.reason
    reloc = est.relocalization()
    assert reloc.needed and reloc.seconds_since_fix > 29.0
    assert err[-1] < 30.0  # 30 s of industrial-grade dead reckoning after GPS
    assert est.log.accepted["gps"] >= 140


@pytest.mark.parametrize("name", ESTIMATORS)
def test_horizontal_uncertainty_threshold_flags_relocalization(name):
    flight, noise, rng = Flight(), imu_preset("consumer-mems"), np.random.default_rng(6)
    imu, _ = imu_samples(flight, 0.0, 40.0, 100.0, noise, rng)
    meas = gps_fixes(flight, np.arange(0.2, 10.0, 0.2), 2.0, 0.1, rng)
    meas += heading_samples(flight, np.arange(0.1, 40.0, 0.1), 0.05, rng)
    est = ESTIMATORS[name](EstimatorConfig(imu=noise, init=GpsInit(), max_latency_s=0.1, fix_timeout_s=100.0,
                                           max_horizontal_sigma_m=10.0))
    r = run(est, imu, meas, flight, 100)
    sigma = np.array([np.sqrt(np.linalg.eigvalsh(c[:2, :2])[-1]) for c in r.covariance])
    tripped = [s == EstimatorStatus.DEGRADED for s in r.status]
    assert not any(tripped[:10]) or all(sigma[:10][np.array(tripped[:10])] > 10.0)
    assert tripped[-1] and "horizontal sigma" in r.estimates[-1].reason
    first = tripped.index(True)
    assert sigma[first] > 10.0 and (first == 0 or sigma[first - 1] <= 10.0 or tripped[first - 1])
    assert est.relocalization().needed
