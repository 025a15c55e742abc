"""IMU noise parameters in the Kalibr convention: the one definition the simulator and the
estimators both read, so their numbers can never disagree.

White noise: discrete sigma = density * sqrt(rate). Bias random walk: per-step sigma =
random_walk / sqrt(rate) (i.e. random_walk * sqrt(dt)).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

from orthonav.nav.errors import ConfigError
from orthonav.nav.validate import non_negative, positive


@dataclass(frozen=True)
class ImuNoise:
    """Kalibr-style IMU noise model plus turn-on bias spread and optional sensor errors."""

    accelerometer_noise_density: float  # m/s^2/sqrt(Hz)
    accelerometer_random_walk: float  # m/s^3/sqrt(Hz)
    gyroscope_noise_density: float  # rad/s/sqrt(Hz)
    gyroscope_random_walk: float  # rad/s^2/sqrt(Hz)
    accelerometer_bias_sigma: float = 0.0  # m/s^2, turn-on bias (1 sigma per axis)
    gyroscope_bias_sigma: float = 0.0  # rad/s, turn-on bias (1 sigma per axis)
    scale_factor_sigma: float = 0.0  # fraction, per axis, fixed per run
    misalignment_sigma: float = 0.0  # rad, small-angle axis misalignment, fixed per run

    def __post_init__(self) -> None:
        for name, value in asdict(self).items():
            non_negative(value, f"imu.{name}", ConfigError)

    def accel_sigma(self, rate_hz: float) -> float:
        """Discrete white-noise sigma of one accelerometer sample at `rate_hz` (m/s²)."""
        return self.accelerometer_noise_density * math.sqrt(positive(rate_hz, "imu.rate_hz", ConfigError))

    def gyro_sigma(self, rate_hz: float) -> float:
        return self.gyroscope_noise_density * math.sqrt(positive(rate_hz, "imu.rate_hz", ConfigError))

    def accel_bias_step_sigma(self, rate_hz: float) -> float:
        """Sigma of one random-walk step of the accelerometer bias (m/s²)."""
        return self.accelerometer_random_walk / math.sqrt(positive(rate_hz, "imu.rate_hz", ConfigError))

    def gyro_bias_step_sigma(self, rate_hz: float) -> float:
        return self.gyroscope_random_walk / math.sqrt(positive(rate_hz, "imu.rate_hz", ConfigError))


# Presets. Orders of magnitude from public datasheets (noise densities) with random walks of
# the size Kalibr users typically configure for each class; they are a starting point, not a
# datasheet for a specific part.
IMU_PRESETS: dict[str, ImuNoise] = {
    # Phone/drone-class MEMS (BMI088/ICM-42688-like): 170 ug/sqrt(Hz), 0.014 deg/s/sqrt(Hz).
    "consumer-mems": ImuNoise(1.7e-3, 3.0e-4, 2.4e-4, 2.0e-5, accelerometer_bias_sigma=0.05, gyroscope_bias_sigma=2e-3),
    # Industrial MEMS (ADIS1649x-like).
    "industrial": ImuNoise(4.0e-4, 4.0e-5, 3.5e-5, 1.0e-6, accelerometer_bias_sigma=0.01, gyroscope_bias_sigma=2e-4),
    # Tactical grade (fibre-optic/ring-laser class).
    "tactical": ImuNoise(1.0e-4, 2.0e-6, 5.0e-6, 5.0e-8, accelerometer_bias_sigma=2e-3, gyroscope_bias_sigma=5e-6),
}


def imu_preset(name: str) -> ImuNoise:
    try:
        return IMU_PRESETS[name]
    except KeyError:
        raise ConfigError(f"imu.preset: unknown preset {name!r}; expected one of {sorted(IMU_PRESETS)}") from None
