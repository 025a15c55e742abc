"""Message validation and named random streams."""

import numpy as np
import pytest

from orthonav.nav.errors import ConfigError, MeasurementError
from orthonav.nav.imu_model import IMU_PRESETS, ImuNoise, imu_preset
from orthonav.nav.messages import AbsoluteFix, CameraFrame, ImuSample, NavEstimate
from orthonav.nav.rng import rng_for


def test_imu_sample_rejects_bad_fields():
    ImuSample(0.0, [0, 0, -9.81], [0, 0, 0], 0.005)
    with pytest.raises(MeasurementError, match="specific_force"):
        ImuSample(0.0, [0, 0, float("nan")], [0, 0, 0], 0.005)
    with pytest.raises(MeasurementError, match="angular_rate"):
        ImuSample(0.0, [0, 0, -9.81], [0, 0], 0.005)
    with pytest.raises(MeasurementError, match="dt"):
        ImuSample(0.0, [0, 0, -9.81], [0, 0, 0], 0.0)


def test_fix_arrival_not_before_capture():
    with pytest.raises(MeasurementError, match="t_arrival"):
        AbsoluteFix(t=5.0, position_ned=[0, 0, 0], cov_position=np.eye(3), t_arrival=4.0)


def test_camera_frame_gray_and_mask():
    rgb = np.zeros((4, 6, 3), np.uint8)
    rgb[..., 1] = 200
    f = CameraFrame(1.0, rgb)
    assert f.gray.shape == (4, 6) and int(f.gray[0, 0]) == round(0.587 * 200)
    with pytest.raises(MeasurementError, match="valid"):
        CameraFrame(1.0, rgb, valid=np.ones((3, 3), bool))
    with pytest.raises(MeasurementError, match="uint8"):
        CameraFrame(1.0, rgb.astype(np.float32))


def test_nav_estimate_status():
    e = NavEstimate(0.0, np.zeros(3), np.zeros(3), [1, 0, 0, 0], np.zeros(3), np.zeros(3), np.eye(15), status="degraded")
    assert e.status.value == "degraded" and e.cov_position.shape == (3, 3)


def test_named_streams_are_stable_and_independent():
    a1 = rng_for(7, "imu").normal(size=5)
    a2 = rng_for(7, "imu").normal(size=5)
    b = rng_for(7, "gps").normal(size=5)
    c = rng_for(8, "imu").normal(size=5)
    assert np.array_equal(a1, a2)
    assert not np.allclose(a1, b) and not np.allclose(a1, c)
    with pytest.raises(ConfigError, match="seed"):
        rng_for(-1, "imu")


def test_imu_noise_discretisation():
    n = ImuNoise(2e-3, 1e-4, 3e-4, 2e-5)
    assert n.accel_sigma(200.0) == pytest.approx(2e-3 * np.sqrt(200.0))
    assert n.accel_bias_step_sigma(200.0) == pytest.approx(1e-4 / np.sqrt(200.0))
    assert set(IMU_PRESETS) == {"consumer-mems", "industrial", "tactical"}
    with pytest.raises(ConfigError, match="imu.preset"):
        imu_preset("navigation-grade")
    with pytest.raises(ConfigError, match="gyroscope_noise_density"):
        ImuNoise(1e-3, 1e-4, -1.0, 1e-5)
