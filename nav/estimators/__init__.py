"""Estimators behind one interface (`Estimator`): the GTSAM factor graph (default) and an
error-state EKF baseline. Pure estimation: numpy, scipy, gtsam, filterpy.

    from orthonav.nav.estimators import EstimatorConfig, PriorInit, make_estimator
    est = make_estimator("gtsam", EstimatorConfig(imu=imu_preset("industrial"), init=PriorInit(...)))
    est.push(imu_sample); est.push(fix); nav = est.estimate()
"""

from orthonav.nav.errors import EstimatorError
from orthonav.nav.estimators.base import (
    Estimator,
    EstimatorConfig,
    GateConfig,
    GpsInit,
    MeasurementLog,
    MeasurementRejection,
    NisRecord,
    PriorInit,
    Relocalization,
)
from orthonav.nav.estimators.ekf import EkfEstimator
from orthonav.nav.estimators.fusion import horizontal_widening
from orthonav.nav.estimators.gtsam_estimator import GtsamConfig, GtsamEstimator
from orthonav.nav.estimators.strapdown import earth_rate_ned
from orthonav.nav.metrics import horizontal_sigma

ESTIMATORS = {"gtsam": GtsamEstimator, "ekf": EkfEstimator}


def make_estimator(name: str, config: EstimatorConfig, gtsam_config: GtsamConfig | None = None) -> Estimator:
    """Build an estimator by name ("gtsam", the default choice, or "ekf")."""
    if name == "gtsam":
        return GtsamEstimator(config, gtsam_config)
    if name == "ekf":
        if gtsam_config is not None:
            raise EstimatorError("gtsam_config: only applies to the 'gtsam' estimator")
        return EkfEstimator(config)
    raise EstimatorError(f"estimator: expected one of {sorted(ESTIMATORS)}, got {name!r}")


__all__ = ["ESTIMATORS", "EkfEstimator", "Estimator", "EstimatorConfig", "GateConfig", "GpsInit", "GtsamConfig",
           "GtsamEstimator", "MeasurementLog", "MeasurementRejection", "NisRecord", "PriorInit", "Relocalization",
           "earth_rate_ned", "horizontal_sigma", "horizontal_widening", "make_estimator"]
