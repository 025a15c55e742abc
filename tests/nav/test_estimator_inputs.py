"""Ill-posed input never raises out of an estimator: it is rejected with a reason and counted,
or (for a solver failure) turns the status to failed with the solver's message."""

import numpy as np
import pytest

from orthonav.nav.errors import EstimatorError
from orthonav.nav.estimators import base
from orthonav.nav.estimators.base import EstimatorConfig, GateConfig, GpsInit, PriorInit
from orthonav.nav.estimators.ekf import EkfEstimator
from orthonav.nav.estimators.gtsam_estimator import GtsamConfig, GtsamEstimator
from orthonav.nav.imu_model import ImuNoise, imu_preset
from orthonav.nav.messages import AbsoluteFix, BaroSample, CameraFrame, EstimatorStatus, HeadingSample, ImuSample
from orthonav.nav.synthetic_flight import Flight, imu_samples

ESTIMATORS = {"gtsam": GtsamEstimator, "ekf": EkfEstimator}
FLIGHT = Flight()
IMU, _ = imu_samples(FLIGHT, 0.0, 4.0, 100.0)


def unchecked(cls, **fields):
    """A message object that skipped its constructor's validation (as a careless decoder might)."""
    obj = object.__new__(cls)
    for k, v in fields.items():
        object.__setattr__(obj, k, v)
    return obj


def make(name, **cfg):
    prior = PriorInit(FLIGHT.position(0)[0], FLIGHT.velocity(0)[0], FLIGHT.attitude(0)[0], t=0.0)
    return ESTIMATORS[name](EstimatorConfig(imu=imu_preset("industrial"), init=prior, max_latency_s=0.2, **cfg))


def feed(est, until: float):
    for s in IMU:
        if s.t <= until:
            est.push(s)


def good_fix(t: float) -> AbsoluteFix:
    return AbsoluteFix(t, FLIGHT.position(t)[0], np.eye(3) * 9.0, t + 0.1)


@pytest.mark.parametrize("name", ESTIMATORS)
def test_bad_measurements_are_rejected_with_reasons(name):
    est = make(name)
    feed(est, 1.0)
    p = FLIGHT.position(1.0)[0]
    cases = [
        (AbsoluteFix(0.9, p, np.zeros((3, 3)), 1.0), "fix", base.BAD_COVARIANCE),
        (AbsoluteFix(0.9, p, np.diag([9.0, 9.0, -1.0]), 1.0), "fix", base.BAD_COVARIANCE),
        (unchecked(AbsoluteFix, t=0.9, position_ned=np.array([np.nan, 0, 0]), cov_position=np.eye(3), t_arrival=1.0),
         "fix", base.INVALID),
        (unchecked(AbsoluteFix, t=0.9, position_ned=np.zeros(2), cov_position=np.eye(3), t_arrival=1.0), "fix",
         base.INVALID),
        (unchecked(AbsoluteFix, t=0.9, position_ned=p, cov_position=np.eye(3), t_arrival=0.5), "fix", base.INVALID),
        (unchecked(ImuSample, t=1.01, specific_force=np.array([0.0, np.inf, -9.8]), angular_rate=np.zeros(3), dt=0.01),
         "imu", base.INVALID),
        (unchecked(ImuSample, t=1.01, specific_force=None, angular_rate=np.zeros(3), dt=0.01), "imu", base.INVALID),
        (ImuSample(1.01, np.array([0.0, 0.0, 5e3]), np.zeros(3), 0.01), "imu", base.INVALID),
        (ImuSample(0.5, np.array([0.0, 0.0, -9.8]), np.zeros(3), 0.01), "imu", base.TIME_NOT_INCREASING),
        (ImuSample(1.0, np.array([0.0, 0.0, -9.8]), np.zeros(3), 0.01), "imu", base.TIME_NOT_INCREASING),
        (unchecked(BaroSample, t=0.9, height_m=float("nan"), sigma_m=1.0), "baro", base.INVALID),
        (unchecked(HeadingSample, t=0.9, yaw_rad=0.1, sigma_rad=0.0), "heading", base.BAD_COVARIANCE),
        (AbsoluteFix(0.3, p, np.eye(3) * 9.0, 1.0), "fix", base.TOO_LATE),  # capture 0.7 s ago > horizon
        (AbsoluteFix(1e6, p, np.eye(3) * 9.0, 1e6), "fix", base.AHEAD),  # a bad clock
        (CameraFrame(0.9, np.zeros((4, 4), np.uint8)), "CameraFrame", base.UNSUPPORTED),
        ("not a measurement", "str", base.UNSUPPORTED),
    ]
    for m, kind, code in cases:
        before = est.log.n_rejected(kind, code)
        assert est.push(m) is False, (m, code)
        assert est.log.n_rejected(kind, code) == before + 1, (kind, code, est.log.summary())
        assert est.log.recent_rejections[-1].code == code
    assert "positive definite" in [r.message for r in est.log.recent_rejections if r.code == base.BAD_COVARIANCE][0]
    # The estimator is unharmed: good data keeps flowing and fusing.
    assert est.push(good_fix(1.2))
    feed(est, 4.0)
    assert est.log.accepted["fix"] == 1
    e = est.estimate()
    assert e.status == EstimatorStatus.HEALTHY
    assert np.linalg.norm(e.position_ned - FLIGHT.position(e.t)[0]) < 1.0


@pytest.mark.parametrize("name", ESTIMATORS)
def test_gated_fix_is_counted_with_its_nis(name):
    est = make(name)
    feed(est, 2.0)
    far = AbsoluteFix(1.9, FLIGHT.position(1.9)[0] + np.array([300.0, 0.0, 0.0]), np.eye(3) * 9.0, 2.0)
    assert est.push(far)  # queued: the gate runs when the horizon reaches its capture time
    feed(est, 3.0)
    assert est.log.n_rejected("fix", base.GATE) == 1
    assert "NIS" in est.log.recent_rejections[-1].message
    assert est.log.nis == []


def test_cholesky_failure_becomes_a_failed_status():
    """gtsam 4.3's Cholesky path rejects this well-posed problem (tactical-grade bias random
    walk); the RuntimeError ends as status `failed` with GTSAM's message, never as a raise.
    The same run under QR (the default) is fine."""
    tactical = imu_preset("tactical")
    prior = PriorInit(FLIGHT.position(0)[0], FLIGHT.velocity(0)[0], FLIGHT.attitude(0)[0], t=0.0)
    results = {}
    for fact in ("CHOLESKY", "QR"):
        est = GtsamEstimator(EstimatorConfig(imu=tactical, init=prior, max_latency_s=0.0),
                             GtsamConfig(factorization=fact, smoother="isam2", keyframe_interval_s=0.5))
        for s in IMU:
            est.push(s)
            if abs(s.t - round(s.t)) < 1e-9:
                est.push(good_fix(s.t))
        results[fact] = (est, est.estimate())
    est, e = results["CHOLESKY"]
    assert e.status == EstimatorStatus.FAILED
    assert "Indeterminant" in e.reason or "Indeterminate" in e.reason, e.reason
    assert est.failed is not None
    assert est.push(IMU[-1]) is False and est.log.n_rejected(code=base.FAILED) >= 1
    assert est.relocalization().needed
    est, e = results["QR"]
    assert e.status == EstimatorStatus.HEALTHY and est.failed is None
    assert est.log.accepted["fix"] == 4


@pytest.mark.parametrize("name", ESTIMATORS)
def test_estimate_before_initialization_and_outside_the_window(name):
    cfg = EstimatorConfig(imu=imu_preset("industrial"), init=GpsInit())
    est = ESTIMATORS[name](cfg)
    e = est.estimate(0.0)
    assert e.status == EstimatorStatus.FAILED and "not initialized" in e.reason
    est.push(IMU[0])
    assert est.push(good_fix(0.0)) is True  # queued, then not usable before initialization
    feed(est, 1.0)
    assert est.log.n_rejected("fix", base.NOT_INITIALIZED) == 1
    est = make(name)
    feed(est, 1.0)
    with pytest.raises(EstimatorError, match="estimate\\(t=5.0\\)"):
        est.estimate(5.0)
    with pytest.raises(EstimatorError, match="horizon"):
        est.estimate(0.1)


def test_configuration_errors_name_the_field():
    prior = PriorInit(np.zeros(3), np.zeros(3), np.array([1.0, 0, 0, 0]))
    with pytest.raises(EstimatorError, match="imu.gyroscope_random_walk"):
        EstimatorConfig(imu=ImuNoise(1e-3, 1e-4, 1e-4, 0.0), init=prior)
    with pytest.raises(EstimatorError, match="gate.kernel"):
        GateConfig(kernel="tukey")
    with pytest.raises(EstimatorError, match="init.attitude"):
        PriorInit(np.zeros(3), np.zeros(3), np.array([1.0, 1.0, 0, 0]))
    with pytest.raises(EstimatorError, match="init.attitude_sigma_rad"):
        PriorInit(np.zeros(3), np.zeros(3), np.array([1.0, 0, 0, 0]), attitude_sigma_rad=(0.1, 0.1, 4.0))
    with pytest.raises(EstimatorError, match="gtsam.smoother"):
        GtsamConfig(smoother="batch")
    with pytest.raises(EstimatorError, match="config"):
        EkfEstimator({"imu": "industrial"})


@pytest.mark.parametrize("name", ESTIMATORS)
def test_restart_from_a_previous_estimate(name):
    """After a failure the caller restarts from the last estimate (PriorInit.from_estimate)."""
    est = make(name)
    feed(est, 2.0)
    last = est.estimate()
    prior = PriorInit.from_estimate(last, inflate=2.0)
    assert prior.t == last.t and np.allclose(prior.position_ned, last.position_ned)
    assert np.allclose(prior.position_sigma_m, 2.0 * np.sqrt(np.diag(last.covariance)[:3]))
    again = ESTIMATORS[name](EstimatorConfig(imu=imu_preset("industrial"), init=prior, max_latency_s=0.0))
    for s in IMU:
        if s.t > last.t:
            again.push(s)
    e = again.estimate()
    assert np.linalg.norm(e.position_ned - FLIGHT.position(e.t)[0]) < 0.1
    assert np.allclose(np.sqrt(e.covariance[0, 0]), 2.0 * np.sqrt(last.covariance[0, 0]), rtol=0.5)


def test_fixes_at_one_capture_time_share_a_keyframe():
    est = make("gtsam")
    feed(est, 1.3)
    n = est.keyframes()
    assert est.push(good_fix(1.2)) and est.push(good_fix(1.2))
    feed(est, 1.6)
    assert est.log.accepted["fix"] == 2
    assert est.keyframes() == n + 1
    assert np.linalg.norm(est.estimate().position_ned - FLIGHT.position(1.6)[0]) < 1.0
