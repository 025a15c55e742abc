"""Frames and rotations: the conventions every other module relies on."""

import numpy as np
import pytest

from orthonav.nav.errors import ConfigError
from orthonav.nav.geo import LocalFrame, crs_to_wgs84, ecef_to_ned_rotation, ned_to_ecef_quat, wgs84_to_crs
from orthonav.nav.rotation import (
    dcm_to_quat,
    euler_from_quat,
    quat_from_euler,
    quat_from_euler_floats,
    quat_multiply,
    quat_multiply_floats,
    quat_normalize_floats,
    quat_rotate,
    quat_to_dcm,
    quat_to_rotvec,
    rotvec_to_quat,
    wrap_angle,
)


def test_ned_round_trip_and_axes():
    f = LocalFrame(44.0561, -123.0690, 108.0)
    ned = f.geodetic_to_ned(44.0561 + 0.001, -123.0690, 108.0)
    assert ned[0] == pytest.approx(111.1, abs=0.5)  # 0.001 deg of latitude ~ 111 m north
    assert abs(ned[1]) < 1e-6
    back = f.ned_to_geodetic(np.array([[100.0, -50.0, -20.0]]))
    assert np.allclose(f.geodetic_to_ned(back[:, 0], back[:, 1], back[:, 2]), [[100.0, -50.0, -20.0]], atol=1e-6)
    up = f.geodetic_to_ned(44.0561, -123.0690, 118.0)
    assert up[2] == pytest.approx(-10.0, abs=1e-6)  # height up is down negative


def test_local_frame_rejects_bad_origin():
    with pytest.raises(ConfigError, match="lat"):
        LocalFrame(95.0, 0.0)
    with pytest.raises(ConfigError, match="lon"):
        LocalFrame(10.0, float("nan"))


def test_crs_round_trip():
    lat, lon = crs_to_wgs84("EPSG:32610", 494004.0, 4878761.0)
    assert float(lat) == pytest.approx(44.061993, abs=2e-6)
    assert float(lon) == pytest.approx(-123.074865, abs=2e-6)
    x, y = wgs84_to_crs("EPSG:32610", lat, lon)
    assert float(x) == pytest.approx(494004.0, abs=1e-3) and float(y) == pytest.approx(4878761.0, abs=1e-3)


def test_euler_quat_dcm_consistency():
    rng = np.random.default_rng(0)
    for _ in range(50):
        r, p, y = rng.uniform(-1.2, 1.2), rng.uniform(-1.2, 1.2), rng.uniform(-3.1, 3.1)
        q = quat_from_euler(r, p, y)
        assert np.allclose(euler_from_quat(q), [r, p, y], atol=1e-9)
        c = quat_to_dcm(q)
        assert np.allclose(c @ c.T, np.eye(3), atol=1e-12)
        assert np.allclose(dcm_to_quat(c), q, atol=1e-9)
        v = rng.normal(size=3)
        assert np.allclose(quat_rotate(q, v), c @ v)


def test_float_fast_paths_match_the_array_functions():
    # The per-step truth composes attitudes through these scalar helpers.
    rng = np.random.default_rng(1)
    for _ in range(50):
        rpy = rng.uniform(-3.1, 3.1), rng.uniform(-1.5, 1.5), rng.uniform(-3.1, 3.1)
        q = quat_from_euler_floats(*rpy)
        assert np.allclose(quat_normalize_floats(q), quat_from_euler(*rpy), atol=1e-12)
        a, b = quat_from_euler(*rng.normal(size=3)), -quat_from_euler(*rng.normal(size=3))
        assert np.allclose(quat_multiply_floats(a, b), quat_multiply(a, b), atol=1e-15)
        n = quat_normalize_floats(2.0 * b)  # w < 0 in, canonical sign out
        assert n[0] >= 0 and np.allclose(n, -b)
        lat, lon = rng.uniform(-89.0, 89.0), rng.uniform(-180.0, 360.0)
        assert np.allclose(quat_to_dcm(np.array(ned_to_ecef_quat(lat, lon))), ecef_to_ned_rotation(lat, lon).T, atol=1e-12)


def test_yaw_rotates_body_forward_to_heading():
    c = quat_to_dcm(quat_from_euler(0.0, 0.0, np.pi / 2))
    assert np.allclose(c @ [1, 0, 0], [0, 1, 0], atol=1e-12)  # nose east at yaw 90 deg
    c = quat_to_dcm(quat_from_euler(np.radians(30), 0.0, 0.0))
    assert (c @ [0, 1, 0])[2] > 0  # right wing down for positive roll


def test_rotvec_round_trip_and_composition():
    phi = np.array([0.1, -0.2, 0.3])
    q = rotvec_to_quat(phi)
    assert np.allclose(quat_to_rotvec(q), phi, atol=1e-12)
    q2 = quat_multiply(q, rotvec_to_quat(-phi))
    assert np.allclose(q2, [1, 0, 0, 0], atol=1e-12)
    assert np.allclose(rotvec_to_quat(np.zeros(3)), [1, 0, 0, 0])


def test_wrap_angle():
    assert wrap_angle(3 * np.pi) == pytest.approx(np.pi)
    assert wrap_angle(-np.pi) == pytest.approx(np.pi)
    assert wrap_angle(0.5) == pytest.approx(0.5)
