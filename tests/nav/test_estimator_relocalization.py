"""A relocalization fix far from an overconfident estimate: the ordinary gate refuses it; the
same fix stating the prior it was searched under (`AbsoluteFix.prior_sigma_m`) is gated against
the widened covariance, accepted, and the estimate jumps to it -- for both estimators."""

import dataclasses

import numpy as np
import pytest

from orthonav.nav.estimators.base import EstimatorConfig, PriorInit
from orthonav.nav.estimators.ekf import EkfEstimator
from orthonav.nav.estimators.gtsam_estimator import GtsamEstimator
from orthonav.nav.imu_model import imu_preset
from orthonav.nav.synthetic_flight import Flight, baro_samples, fixes, heading_samples, imu_samples, run

ESTIMATORS = {"gtsam": GtsamEstimator, "ekf": EkfEstimator}
NOISE = imu_preset("industrial")
OFFSET = np.array([240.0, -180.0, 0.0])  # 300 m: the estimator believes 5 m


def _kidnapped(name: str, late: list) -> tuple:
    """20 s: prior 300 m off claiming 5 m; baro + heading; then `late` fixes (at 10 s and on)."""
    flight = Flight()
    rng = np.random.default_rng(3)
    imu, _ = imu_samples(flight, 0.0, 20.0, 100.0, NOISE, rng)
    q = flight.attitude(0.0)[0]
    prior = PriorInit(flight.position(0.0)[0] + OFFSET, flight.velocity(0.0)[0], q, 5.0, 0.5, (0.01, 0.01, 0.03), t=0.0)
    est = ESTIMATORS[name](EstimatorConfig(imu=NOISE, init=prior, max_latency_s=0.3))
    meas = baro_samples(flight, np.arange(0.05, 20.0, 0.05), 1.0, rng)
    meas += heading_samples(flight, np.arange(0.1, 20.0, 0.1), 0.05, rng) + late
    return run(est, imu, meas, flight, 100), est, flight


@pytest.mark.parametrize("name", ESTIMATORS)
def test_widened_gate_accepts_a_correct_far_fix(name):
    flight = Flight()
    rng = np.random.default_rng(5)
    good = fixes(flight, np.arange(10.0, 20.0, 1.0), 1.0, rng, latency=0.2)
    # Ordinary fixes: each one is ~60 sigma from the overconfident estimate, all gated out.
    r, est, _ = _kidnapped(name, good)
    assert est.log.n_rejected("fix", "gate") == len(good) and est.log.accepted["fix"] == 0
    assert np.linalg.norm(r.position[-1, :2] - r.truth[-1, :2]) > 250.0
    # The first fix says it came from a 200 m search: widened, accepted, and the rest follow.
    searched = [dataclasses.replace(good[0], prior_sigma_m=200.0), *good[1:]]
    r, est, _ = _kidnapped(name, searched)
    assert est.log.accepted["fix"] == len(good) and est.log.n_rejected("fix") == 0
    assert len(est.widenings) == 1 and est.widenings[0] == (pytest.approx(10.0), 200.0)
    assert est.nis[0].nis < 16.3  # inside the 0.999 gate of 3 dof, against the widened covariance
    after = r.t >= 12.0
    assert np.linalg.norm(r.position[after, :2] - r.truth[after, :2], axis=1).max() < 5.0
    assert np.sqrt(np.linalg.eigvalsh(r.covariance[-1, :2, :2])[-1]) < 3.0  # back to fix-level sigma


@pytest.mark.parametrize("name", ESTIMATORS)
def test_widened_gate_still_rejects_what_lies_outside_it(name):
    """A fix 2 km from the estimate is outside even a 200 m widening: rejected, nothing widened."""
    flight = Flight()
    far = fixes(flight, np.array([10.0]), 1.0, np.random.default_rng(6), latency=0.2)[0]
    far = dataclasses.replace(far, position_ned=far.position_ned + np.array([2000.0, 0.0, 0.0]), prior_sigma_m=200.0)
    _, est, _ = _kidnapped(name, [far])
    assert est.log.n_rejected("fix", "gate") == 1 and est.widenings == []
    assert "widened to 200 m" in est.log.recent_rejections[-1].message
