"""The compass bias state and the camera's heading in both estimators: a biased compass is
learnt from GPS manoeuvres and from the fixes' heading, a fix far off in heading corrects an
honest prior, a heading-searched fix corrects a wrong confident one, and a compass whose
bias steps is re-learnt instead of turning the estimate."""

import math

import numpy as np
import pytest

from orthonav.nav.estimators.base import EstimatorConfig, GpsInit, PriorInit
from orthonav.nav.estimators.ekf import EkfEstimator
from orthonav.nav.estimators.gtsam_estimator import GtsamEstimator
from orthonav.nav.imu_model import imu_preset
from orthonav.nav.messages import UNKNOWN_YAW_SIGMA
from orthonav.nav.rotation import euler_from_quat, quat_from_euler, wrap_angle
from orthonav.nav.synthetic_flight import Flight, fixes, gps_fixes, heading_samples, imu_samples, run

ESTIMATORS = {"gtsam": GtsamEstimator, "ekf": EkfEstimator}
BIAS = math.radians(25.0)


def yaw_error(r, flight) -> np.ndarray:
    d = euler_from_quat(np.array([e.attitude for e in r.estimates]))[:, 2] - flight.euler(r.t)[0][:, 2]
    return np.abs(wrap_angle(d))


def prior_with_yaw_error(flight: Flight, error_rad: float, sigma_rad: float) -> PriorInit:
    roll, pitch, yaw = flight.euler(0.0)[0][0]
    return PriorInit(flight.position(0.0)[0], flight.velocity(0.0)[0], quat_from_euler(roll, pitch, yaw + error_rad),
                     1.0, 0.2, (0.01, 0.01, sigma_rad), t=0.0)


@pytest.mark.parametrize("name", ESTIMATORS)
def test_compass_bias_is_learnt_from_gps_manoeuvres(name):
    """25 deg of compass bias the estimator is not told of: GPS velocity through the turns
    observes the heading, so the bias comes out within 2 deg and the heading stays honest."""
    flight, noise, rng = Flight(), imu_preset("consumer-mems"), np.random.default_rng(11)
    imu, _ = imu_samples(flight, 0.0, 60.0, 100.0, noise, rng)
    meas = gps_fixes(flight, np.arange(0.2, 60.0, 0.2), 1.5, 0.1, rng)
    meas += heading_samples(flight, np.arange(0.1, 60.0, 0.1), math.radians(2.0), rng, bias=BIAS)
    est = ESTIMATORS[name](EstimatorConfig(imu=noise, init=GpsInit(), max_latency_s=0.1))
    r = run(est, imu, meas, flight, 100)
    bias, sigma = est.heading_bias
    assert abs(bias - BIAS) < math.radians(2.0)
    assert abs(bias - BIAS) < 3.0 * sigma
    d_yaw = yaw_error(r, flight)
    assert d_yaw[-10:].max() < math.radians(3.0)
    # The factor graph's heading covariance is honest throughout; the EKF, linearized 25 deg off
    # at first, is overconfident (3-4σ) until about 40 s: the filter's known weakness.
    if name == "gtsam":
        settled = r.t > 5.0
        assert np.all(d_yaw[settled] < 3.0 * np.sqrt(r.covariance[settled, 8, 8]) + 0.005)
    assert est.log.n_rejected("heading") == 0


@pytest.mark.parametrize("name", ESTIMATORS)
def test_fix_heading_learns_the_compass_bias_without_gps(name):
    """No GPS: fixes at 1 Hz carrying the camera's heading (0.5 deg) against a compass 25 deg off."""
    flight, noise, rng = Flight(), imu_preset("consumer-mems"), np.random.default_rng(12)
    imu, _ = imu_samples(flight, 0.0, 40.0, 100.0, noise, rng)
    meas = fixes(flight, np.arange(1.0, 40.0, 1.0), 2.0, rng, latency=0.2, yaw_sigma=math.radians(0.5))
    meas += heading_samples(flight, np.arange(0.1, 40.0, 0.1), math.radians(2.0), rng, bias=BIAS)
    est = ESTIMATORS[name](EstimatorConfig(imu=noise, init=prior_with_yaw_error(flight, 0.0, 0.02)))
    r = run(est, imu, meas, flight, 100)
    bias, _ = est.heading_bias
    assert abs(bias - BIAS) < math.radians(2.0)
    assert yaw_error(r, flight)[-10:].max() < math.radians(1.0)
    assert est.log.accepted["fix"] == 39


@pytest.mark.parametrize("name", ESTIMATORS)
def test_fix_25_deg_off_an_honest_prior_is_accepted_and_corrects_it(name):
    """The prior heading is 25 deg off and says so (1σ 15 deg): the first fix is accepted and
    its heading pulls the estimate within a degree."""
    flight, noise, rng = Flight(), imu_preset("consumer-mems"), np.random.default_rng(13)
    imu, _ = imu_samples(flight, 0.0, 10.0, 100.0, noise, rng)
    meas = fixes(flight, np.arange(1.0, 10.0, 1.0), 2.0, rng, latency=0.2, yaw_sigma=math.radians(0.5))
    est = ESTIMATORS[name](EstimatorConfig(imu=noise, init=prior_with_yaw_error(flight, BIAS, math.radians(15.0))))
    r = run(est, imu, meas, flight, 10)
    assert est.log.accepted["fix"] == 9 and est.log.n_rejected("fix") == 0
    after_first = r.t > 2.0  # fused once the horizon (max_latency_s) passes its capture
    assert yaw_error(r, flight)[after_first].max() < math.radians(1.0)
    assert yaw_error(r, flight)[0] > math.radians(24.0)


@pytest.mark.parametrize("name", ESTIMATORS)
def test_heading_searched_fix_corrects_a_wrong_confident_prior(name):
    """The prior heading is 120 deg off and claims 10 deg: a fix whose heading was searched
    over the circle (prior_yaw_sigma_rad) widens the heading and corrects it; the same fix
    without that mark is gated out."""
    flight, noise = Flight(), imu_preset("consumer-mems")
    for searched in (False, True):
        rng = np.random.default_rng(14)
        imu, _ = imu_samples(flight, 0.0, 8.0, 100.0, noise, rng)
        meas = fixes(flight, np.arange(1.0, 8.0, 1.0), 2.0, rng, latency=0.2, yaw_sigma=math.radians(0.5),
                     prior_yaw_sigma=UNKNOWN_YAW_SIGMA if searched else 0.0)
        est = ESTIMATORS[name](EstimatorConfig(imu=noise, init=prior_with_yaw_error(flight, math.radians(120.0),
                                                                                     math.radians(10.0))))
        r = run(est, imu, meas, flight, 10)
        if not searched:
            assert est.log.accepted["fix"] == 0 and est.log.n_rejected("fix", "gate") == 7
            continue
        assert est.log.accepted["fix"] == 7
        assert [t for t, _ in est.heading_widenings] == [1.0]
        assert yaw_error(r, flight)[r.t > 2.0].max() < math.radians(1.0)


@pytest.mark.parametrize("name", ESTIMATORS)
def test_compass_bias_step_is_relearnt_not_followed(name):
    """The compass bias steps 0 -> 40 deg at 15 s (a power line) and stays: its samples are
    gated out, after heading_reject_widen_s the bias is widened and re-learnt from the fixes'
    heading; the estimate's heading never follows the compass."""
    flight, noise, rng = Flight(), imu_preset("consumer-mems"), np.random.default_rng(15)
    imu, _ = imu_samples(flight, 0.0, 45.0, 100.0, noise, rng)
    meas = fixes(flight, np.arange(1.0, 45.0, 1.0), 2.0, rng, latency=0.2, yaw_sigma=math.radians(0.5))
    meas += heading_samples(flight, np.arange(0.1, 45.0, 0.1), math.radians(2.0), rng,
                            bias=lambda t: np.where(t >= 15.0, math.radians(40.0), 0.0))
    est = ESTIMATORS[name](EstimatorConfig(imu=noise, init=prior_with_yaw_error(flight, 0.0, 0.02)))
    r = run(est, imu, meas, flight, 100)
    assert len(est.bias_widenings) == 1 and 19.9 < est.bias_widenings[0] < 21.0
    assert abs(est.heading_bias[0] - math.radians(40.0)) < math.radians(2.0)
    assert yaw_error(r, flight).max() < math.radians(2.0)
    assert est.log.accepted["fix"] == 44
