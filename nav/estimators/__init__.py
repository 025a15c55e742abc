"""Estimators behind one interface (`Estimator`): the GTSAM factor graph (default) and an
error-state EKF baseline."""
