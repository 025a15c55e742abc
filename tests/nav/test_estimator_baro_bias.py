"""The barometer bias state: a baro reading `BIAS` metres high, with fixes that see the true
height, is explained by the bias (estimated within its sigma) instead of pulling the vertical
position off with a falsely small sigma; configuration of the bias state is validated."""

import numpy as np
import pytest

from orthonav.nav.baro_model import BARO_BIAS_RANDOM_WALK
from orthonav.nav.errors import EstimatorError
from orthonav.nav.estimators.base import EstimatorConfig
from orthonav.nav.estimators.ekf import EkfEstimator
from orthonav.nav.estimators.gtsam_estimator import GtsamEstimator
from orthonav.nav.imu_model import imu_preset
from orthonav.nav.messages import BaroSample
from orthonav.nav.synthetic_flight import Flight, baro_samples, drawn_prior, fixes, imu_samples, run

ESTIMATORS = {"gtsam": GtsamEstimator, "ekf": EkfEstimator}
NOISE = imu_preset("industrial")
BIAS = 2.0
DURATION = 60.0


def biased_run(name: str, seed: int = 3):
    flight = Flight()
    rng = np.random.default_rng(seed)
    imu, _ = imu_samples(flight, 0.0, DURATION, 100.0, NOISE, rng)
    est = ESTIMATORS[name](EstimatorConfig(imu=NOISE, init=drawn_prior(flight, rng), max_latency_s=0.3,
                                           baro_bias_sigma_m=3.0))
    meas = fixes(flight, np.arange(1.0, DURATION, 1.0), 3.0, rng, latency=0.2)
    meas += [BaroSample(b.t, b.height_m + BIAS, b.sigma_m)
             for b in baro_samples(flight, np.arange(0.05, DURATION, 0.05), 0.3, rng)]
    return run(est, imu, meas, flight, 100), est


@pytest.mark.parametrize("name", list(ESTIMATORS))
def test_baro_bias_is_estimated_and_vertical_stays_consistent(name):
    r, est = biased_run(name)
    bias, sigma = est.baro_bias
    print(f"{name}: baro bias {bias:.2f} +- {sigma:.2f} m (true {BIAS})")
    assert 0.0 < sigma < 0.8  # 59 fixes of 3 m pin it to ~0.4 m
    assert abs(bias - BIAS) < 3.0 * sigma
    assert est.log.accepted["baro"] > 0.99 * len(np.arange(0.05, DURATION, 0.05)) - 10  # none gated away
    keep = r.t >= 30.0
    err_d = r.position[keep, 2] - r.truth[keep, 2]
    sig_d = np.sqrt(r.covariance[keep, 2, 2])
    # Unmodelled, the 2 m offset would sit in the height with a sigma of a few cm.
    assert np.all(np.abs(err_d) < 3.5 * sig_d), np.max(np.abs(err_d) / sig_d)
    assert r.covariance.shape[1:] == (15, 15)  # NavEstimate keeps STATE_ORDER


def test_estimators_agree_on_the_bias():
    (_, g), (_, e) = biased_run("gtsam"), biased_run("ekf")
    assert abs(g.baro_bias[0] - e.baro_bias[0]) < 0.5 * g.baro_bias[1]
    assert g.baro_bias[1] == pytest.approx(e.baro_bias[1], rel=0.2)


def test_baro_bias_config_defaults_and_validation():
    cfg = EstimatorConfig(imu=NOISE, init=drawn_prior(Flight(), np.random.default_rng(0)))
    assert cfg.baro_bias_random_walk == BARO_BIAS_RANDOM_WALK
    for field in ("baro_bias_random_walk", "baro_bias_sigma_m"):
        with pytest.raises(EstimatorError, match=field):
            EstimatorConfig(imu=NOISE, init=cfg.init, **{field: 0.0})


def test_simulator_default_matches_the_estimator_default():
    from orthonav.sim.sensors import BaroConfig

    assert BaroConfig().bias_random_walk == EstimatorConfig.__dataclass_fields__["baro_bias_random_walk"].default
