"""IMU-only prediction: both estimators follow an analytic trajectory from a perfect IMU, and
with a noisy IMU their position error grows the way their own covariance says."""

import numpy as np
import pytest

from orthonav.nav.estimators.base import EstimatorConfig, PriorInit
from orthonav.nav.estimators.ekf import EkfEstimator
from orthonav.nav.estimators.gtsam_estimator import GtsamEstimator
from orthonav.nav.estimators.strapdown import earth_rate_ned
from orthonav.nav.imu_model import imu_preset
from orthonav.nav.messages import ImuSample
from orthonav.nav.metrics import chi2_band, nees
from orthonav.nav.rotation import quat_conjugate, quat_multiply, quat_to_rotvec
from orthonav.nav.synthetic_flight import Flight, G, imu_samples, run

ESTIMATORS = {"gtsam": GtsamEstimator, "ekf": EkfEstimator}


def exact_prior(flight: Flight, **sigmas) -> PriorInit:
    s = dict(position_sigma_m=0.01, velocity_sigma_mps=0.001, attitude_sigma_rad=1e-4) | sigmas
    return PriorInit(flight.position(0)[0], flight.velocity(0)[0], flight.attitude(0)[0], t=0.0, **s)


@pytest.fixture(scope="module")
def noiseless_runs():
    flight = Flight()
    imu, _ = imu_samples(flight, 0.0, 60.0, 200.0)
    out = {}
    for name, cls in ESTIMATORS.items():
        est = cls(EstimatorConfig(imu=imu_preset("industrial"), init=exact_prior(flight), max_latency_s=0.0))
        out[name] = run(est, imu, [], flight, 200)
    return flight, out


@pytest.mark.parametrize("name", ESTIMATORS)
def test_noiseless_imu_prediction_follows_truth(noiseless_runs, name):
    flight, runs = noiseless_runs
    r = runs[name]
    pos_err = np.linalg.norm(r.position - r.truth, axis=1)
    vel_err = np.linalg.norm(np.array([e.velocity_ned for e in r.estimates]) - flight.velocity(r.t), axis=1)
    q_err = quat_multiply(np.array([e.attitude for e in r.estimates]), quat_conjugate(flight.attitude(r.t)))
    att_err = np.linalg.norm(quat_to_rotvec(q_err), axis=1)
    # Only the discretization error of 200 Hz interval-mean samples is left (about 0.05 mm
    # after a minute of 20 m/s flight through turns, with the mid-interval rotation
    # compensation; ~9 cm without it), while an error in gravity sign, frame or bias
    # convention would be hundreds of metres.
    assert pos_err.max() < 1e-3, pos_err.max()
    assert vel_err.max() < 1e-4
    assert att_err.max() < 1e-6
    assert all(s.value == "healthy" for s in r.status[:10])


def test_gtsam_and_ekf_agree_on_the_predicted_covariance(noiseless_runs):
    _, runs = noiseless_runs
    pg, pe = runs["gtsam"].covariance[-1], runs["ekf"].covariance[-1]
    # Same ImuNoise, independent machinery (preintegration + marginal mapping vs an error-state
    # transition): the full 15x15 covariances agree to a fraction of a percent.
    d = np.sqrt(np.diag(pe))
    assert np.max(np.abs((pg - pe) / np.outer(d, d))) < 0.01


@pytest.mark.parametrize("name", ESTIMATORS)
def test_noisy_imu_drift_matches_predicted_covariance(name):
    """20 Monte-Carlo IMU noise draws (consumer MEMS: turn-on bias, white noise, random walk),
    no fixes: the average NEES of the position at 10, 20 and 30 s lies in the 95 % band."""
    flight, noise, seeds, epochs = Flight(), imu_preset("consumer-mems"), range(20), (10.0, 20.0, 30.0)
    cls = ESTIMATORS[name]
    errs, covs, finals = [], [], []
    for seed in seeds:
        imu, _ = imu_samples(flight, 0.0, 30.0, 100.0, noise, np.random.default_rng(seed))
        est = cls(EstimatorConfig(imu=noise, init=exact_prior(flight), max_latency_s=0.0, fix_timeout_s=1e3,
                                  max_horizontal_sigma_m=1e4))
        r = run(est, imu, [], flight, 1000)
        assert np.allclose(r.t, epochs)
        errs.append(r.position - r.truth)
        covs.append(r.covariance[:, :3, :3])
        finals.append(np.sum((r.position[-1] - r.truth[-1]) ** 2))
    errs, covs = np.array(errs), np.array(covs)
    lo, hi = chi2_band(len(seeds), 3)
    for k in range(len(epochs)):
        mean_nees = nees(errs[:, k], covs[:, k]).mean()
        assert lo <= mean_nees <= hi, (epochs[k], mean_nees, (lo, hi))
    rms_final = np.sqrt(np.mean(finals))
    predicted = np.sqrt(np.mean(np.trace(covs[:, -1], axis1=1, axis2=2)))
    assert rms_final > 20.0  # the drift is real (tens of metres after 30 s) ...
    assert 0.6 < rms_final / predicted < 1.5  # ... and as large as predicted


@pytest.mark.parametrize("name", ESTIMATORS)
def test_earth_rate_option_keeps_a_stationary_inertial_imu_level(name):
    """At rest at 45 deg N the inertial gyro sees the Earth rate. With `earth_rate_ned` set the
    estimate stays put; ignoring it (the default) tilts the estimate by ~5e-5 rad/s and the
    error grows with t^3 (about 150 m after two minutes without fixes, even at tactical grade)."""
    earth = earth_rate_ned(45.0)
    q = np.array([1.0, 0.0, 0.0, 0.0])  # level, facing north: body = NED
    imu = [ImuSample(0.01 * (i + 1), np.array([0.0, 0.0, -G]), np.array(earth), 0.01) for i in range(12000)]
    errors = {}
    for label, rate in (("modelled", earth), ("ignored", (0.0, 0.0, 0.0))):
        prior = PriorInit(np.zeros(3), np.zeros(3), q, 0.01, 0.001, 1e-4, t=0.0)
        est = ESTIMATORS[name](EstimatorConfig(imu=imu_preset("tactical"), init=prior, earth_rate_ned=rate,
                                               max_latency_s=0.0))
        for s in imu:
            est.push(s)
        errors[label] = np.linalg.norm(est.estimate().position_ned)
    assert errors["modelled"] < 0.05
    assert errors["ignored"] > 50.0
