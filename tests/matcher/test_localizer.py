"""The localizer on frames rendered by sim's camera at known poses, and its rejections."""

from __future__ import annotations

import math

import numpy as np
import pytest

from orthonav import matcher
from orthonav.matcher import FixRejection, Localizer, LocalizerConfig, NavPrior
from orthonav.matcher.base import Matcher
from orthonav.matcher.localizer import RejectReason
from orthonav.nav.camera import PinholeCamera
from orthonav.nav.errors import ConfigError, MatcherError
from orthonav.nav.messages import AbsoluteFix, CameraFrame, NavEstimate
from orthonav.nav.rotation import quat_from_euler
from orthonav.sim.camera import CameraConfig, CameraRenderer
from orthonav.sim.effects import EffectsConfig, Jpeg, Photometric, SensorNoise

CAMERA = PinholeCamera(640, 480, 60.0)
# The frame differs from the map: contrast, brightness, sensor noise, JPEG.
EFFECTS = EffectsConfig(
    photometric=Photometric(brightness=0.05, contrast=0.85), noise=SensorNoise(read_sigma=2.0), jpeg=Jpeg(quality=85)
)
PRIOR_COV = np.diag([20.0**2, 20.0**2, 10.0**2])

# (truth position NED, truth roll/pitch/yaw, prior offset NED, prior yaw error)
POSES = [
    ((0.0, 0.0, -300.0), (0.0, 0.0, 0.0), (20.0, -15.0, 5.0), 0.05),
    ((150.0, -100.0, -250.0), (0.05, -0.03, 0.6), (-25.0, 10.0, -8.0), -0.06),
    ((-200.0, 120.0, -350.0), (-0.08, 0.06, -2.0), (12.0, 28.0, 3.0), 0.04),
    ((300.0, 200.0, -200.0), (0.03, 0.08, 2.8), (-10.0, -20.0, 0.0), -0.07),
]


@pytest.fixture(scope="module")
def sift_localizer() -> Localizer:
    return Localizer(matcher.load("sift"), LocalizerConfig(latency_s=0.25))


def _render(ortho, pos, rpy, t=1.0):
    renderer = CameraRenderer(ortho, CAMERA, CameraConfig(effects=EFFECTS), seed=7)
    return renderer.render(np.asarray(pos), quat_from_euler(*rpy), t)


def _prior(pos, rpy, offset, dyaw, cov=PRIOR_COV):
    return NavPrior(np.add(pos, offset), quat_from_euler(rpy[0], rpy[1], rpy[2] + dyaw), cov, math.radians(5.0))


def _check_fix(fix, truth_ned, t):
    assert isinstance(fix, AbsoluteFix), fix
    err = fix.position_ned - truth_ned
    assert np.linalg.norm(err[:2]) < 2.0 and abs(err[2]) < 2.0, err
    sigma = np.sqrt(np.diag(fix.cov_position))
    assert np.all(np.abs(err) < 4.0 * sigma), (err, sigma)  # the covariance is not over-confident
    assert np.all(np.linalg.eigvalsh(fix.cov_position) > 0)
    assert fix.t == t and fix.t_arrival == pytest.approx(t + 0.25)
    assert fix.n_inliers >= 100 and fix.n_matches >= fix.n_inliers and 0.5 < fix.score <= 1.0
    return err


@pytest.mark.parametrize(("pos", "rpy", "offset", "dyaw"), POSES)
def test_sift_fix_within_2m_of_truth(autzen, sift_localizer, pos, rpy, offset, dyaw):
    rendered = _render(autzen, pos, rpy)
    result = sift_localizer.localize_detailed(rendered.frame, CAMERA, _prior(pos, rpy, offset, dyaw), autzen)
    _check_fix(result.result, rendered.pose.position_ned, 1.0)
    # PnP also recovers the attitude: within 0.5 deg of the truth.
    assert result.attitude is not None
    dq = np.abs(np.dot(result.attitude, quat_from_euler(*rpy)))
    assert 2 * math.degrees(math.acos(min(1.0, dq))) < 0.5
    assert result.quality.reprojection_rms_px < 1.5
    assert {"crop", "match", "geometry", "total"} <= set(result.timings)


def test_fix_over_dem_terrain(vienna, sift_localizer):
    """Vienna has a DEM: the renderer ray-casts the terrain and PnP uses per-point heights."""
    pos, rpy = (-80.0, 60.0, -200.0), (-0.05, 0.02, -1.2)
    rendered = _render(vienna, pos, rpy)
    fix = sift_localizer.localize(rendered.frame, CAMERA, _prior(pos, rpy, (-20.0, 15.0, -5.0), -0.05), vienna)
    _check_fix(fix, rendered.pose.position_ned, 1.0)


def test_prior_from_a_nav_estimate_and_determinism(autzen, sift_localizer):
    pos, rpy = POSES[1][0], POSES[1][1]
    rendered = _render(autzen, pos, rpy)
    cov = np.diag([400.0, 400.0, 100.0, 1, 1, 1, 1e-4, 1e-4, 0.05**2, 1e-4, 1e-4, 1e-4, 1e-6, 1e-6, 1e-6])
    att = quat_from_euler(0.04, -0.02, 0.65)
    est = NavEstimate(1.0, np.add(pos, (15.0, -12.0, 4.0)), np.zeros(3), att, np.zeros(3), np.zeros(3), cov)
    prior = NavPrior.from_estimate(est)
    assert prior.heading_sigma_rad == pytest.approx(0.05)
    a = sift_localizer.localize(rendered.frame, CAMERA, prior, autzen)
    b = sift_localizer.localize(rendered.frame, CAMERA, prior, autzen)
    _check_fix(a, rendered.pose.position_ned, 1.0)
    np.testing.assert_array_equal(a.position_ned, b.position_ned)
    np.testing.assert_array_equal(a.cov_position, b.cov_position)


# -- rejections -------------------------------------------------------------------------------
def _assert_rejected(result, *reasons):
    assert isinstance(result, FixRejection), result
    assert result.reason in reasons, (result.reason, result.detail)
    assert result.detail and "total" in result.timings


def test_noise_frame_is_rejected(autzen, sift_localizer):
    noise = np.random.default_rng(0).integers(0, 256, (480, 640), dtype=np.uint8)
    result = sift_localizer.localize(CameraFrame(2.0, noise), CAMERA, _prior((0.0, 0.0, -300.0), (0, 0, 0), (0, 0, 0), 0), autzen)
    _assert_rejected(result, RejectReason.TOO_FEW_MATCHES, RejectReason.TOO_FEW_INLIERS)
    assert result.t == 2.0 and "match" in result.timings


def test_prior_far_off_the_map_is_rejected(autzen, sift_localizer):
    frame = _render(autzen, (0.0, 0.0, -300.0), (0, 0, 0)).frame
    result = sift_localizer.localize(frame, CAMERA, _prior((5000.0, 0.0, -300.0), (0, 0, 0), (0, 0, 0), 0), autzen)
    _assert_rejected(result, RejectReason.OFF_MAP)
    assert "outside the map" in result.detail and result.reason == "off_map"


def test_search_window_mostly_off_the_map_is_rejected(autzen, sift_localizer):
    _, north_max, _, east_max = autzen.bounds_ne
    frame = _render(autzen, (0.0, 0.0, -300.0), (0, 0, 0)).frame
    # Prior just inside the north-east corner: three quarters of the window are off the map.
    corner = (north_max - 5.0, east_max - 5.0, -300.0)
    result = sift_localizer.localize(frame, CAMERA, _prior(corner, (0, 0, 0), (0, 0, 0), 0), autzen)
    _assert_rejected(result, RejectReason.OFF_MAP)
    assert "on the map" in result.detail


class _Broken(Matcher):
    name = "broken"

    def _match(self, img0, img1):
        raise RuntimeError("out of memory")


def test_matcher_exception_becomes_a_rejection(autzen):
    frame = _render(autzen, (0.0, 0.0, -300.0), (0, 0, 0)).frame
    result = Localizer(_Broken()).localize(frame, CAMERA, _prior((0.0, 0.0, -300.0), (0, 0, 0), (5, 5, 0), 0), autzen)
    _assert_rejected(result, RejectReason.MATCHER_ERROR)
    assert "broken: RuntimeError: out of memory" in result.detail


def test_fix_outside_a_tight_prior_is_implausible(autzen, sift_localizer):
    pos, rpy = POSES[0][0], POSES[0][1]
    frame = _render(autzen, pos, rpy).frame
    # A confident (1 m) prior 30 m off: the true location is still in the window (the
    # footprint is 350 m wide) and is found, but it contradicts the prior.
    result = sift_localizer.localize(frame, CAMERA, _prior(pos, rpy, (30.0, 0.0, 0.0), 0.0, np.eye(3)), autzen)
    _assert_rejected(result, RejectReason.IMPLAUSIBLE)
    assert "from the prior" in result.detail


def test_prior_under_the_ground_is_degenerate(autzen, sift_localizer):
    frame = _render(autzen, (0.0, 0.0, -300.0), (0, 0, 0)).frame
    result = sift_localizer.localize(frame, CAMERA, _prior((0.0, 0.0, 2.0), (0, 0, 0), (0, 0, 0), 0), autzen)
    _assert_rejected(result, RejectReason.DEGENERATE_GEOMETRY)


def test_prior_looking_at_the_horizon_is_degenerate(autzen, sift_localizer):
    frame = _render(autzen, (0.0, 0.0, -300.0), (0, 0, 0)).frame
    result = sift_localizer.localize(frame, CAMERA, _prior((0.0, 0.0, -300.0), (0.0, 1.2, 0.0), (0, 0, 0), 0), autzen)
    _assert_rejected(result, RejectReason.DEGENERATE_GEOMETRY)
    assert "horizon" in result.detail


# -- bad arguments ----------------------------------------------------------------------------
def test_bad_arguments_raise_naming_the_argument(autzen, sift_localizer):
    frame = CameraFrame(0.0, np.zeros((480, 640), np.uint8))
    prior = _prior((0.0, 0.0, -300.0), (0, 0, 0), (0, 0, 0), 0)
    with pytest.raises(MatcherError, match=r"localize\.frame: image is 640x480 but the camera model is 320x240"):
        sift_localizer.localize(frame, PinholeCamera(320, 240), prior, autzen)
    with pytest.raises(MatcherError, match=r"localize\.prior"):
        sift_localizer.localize(frame, CAMERA, {"position_ned": [0, 0, -300]}, autzen)
    with pytest.raises(MatcherError, match=r"localize\.map"):
        sift_localizer.localize(frame, CAMERA, prior, "autzen")
    with pytest.raises(MatcherError, match=r"prior\.attitude: expected a unit quaternion"):
        NavPrior([0, 0, -300], [2, 0, 0, 0], np.eye(3))
    with pytest.raises(MatcherError, match=r"prior\.cov_position"):
        NavPrior([0, 0, -300], [1, 0, 0, 0], -np.eye(3))


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("latency_s", -0.1),
        ("min_inliers", 3),
        ("min_valid_fraction", 1.5),
        ("max_crop_px", 10000),
        ("gate_sigma", 0.0),
        ("min_matches", 12.5),
    ],
)
def test_bad_config_names_the_field(field, value):
    with pytest.raises(ConfigError, match=rf"localizer\.{field}"):
        LocalizerConfig(**{field: value})


def test_localizer_needs_a_matcher():
    with pytest.raises(ConfigError, match=r"localizer\.matcher"):
        Localizer("sift")
