"""The barometer bias model shared by the simulator and the estimators.

A barometer reads height = -down + bias + white noise; the bias (weather, temperature) drifts
slowly. Both sides default to the same random-walk density, so the estimator's bias state
(EstimatorConfig.baro_bias_random_walk) matches what sim.sensors.BaroConfig simulates unless a
scenario changes one of them. A first-order Gauss-Markov bias with a correlation time much
longer than a flight looks like this random walk over the flight."""

BARO_BIAS_RANDOM_WALK = 0.01  # m/sqrt(s)
