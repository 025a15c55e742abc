"""The localizer's stated fix covariance is honest: on rendered frames (SIFT, the default
calibration) the fix-vs-truth NEES averages near its degrees of freedom, neither far below
(a covariance that throws information away, as the old 4x inflation + 0.5 m floor did: mean
≈ 0.1) nor far above (over-confident). benchmarks/calibrate_fix_covariance.py measures the
same thing on many more frames and matchers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from orthonav import matcher
from orthonav.matcher import Localizer, LocalizerConfig, NavPrior
from orthonav.matcher.localizer import (
    FIX_CORRELATION_TIME_S,
    FIX_COV_CALIBRATION,
    MAX_CORRELATION_FACTOR,
    UNCALIBRATED_FIX_CORRELATION_TIME_S,
    UNCALIBRATED_FIX_COV,
    correlation_factor,
)
from orthonav.nav.camera import PinholeCamera
from orthonav.nav.errors import ConfigError
from orthonav.nav.messages import AbsoluteFix
from orthonav.nav.rng import rng_for
from orthonav.nav.rotation import quat_from_euler
from orthonav.sim.camera import CameraConfig, CameraRenderer
from orthonav.sim.effects import effects_preset

CAMERA = PinholeCamera()  # the closed-loop default, 640x480, 60 deg
FRAMES = 5  # poses per (map, effects)
# Mean NEES of n ≈ 20 χ²(3) draws: 3 ± 1 (1σ), above by ~2σ is over-confident. The SIFT
# calibration leans conservative (benchmark: mean 1.6 of 3, 1.3 of 2 horizontally) so the lower
# edge sits below that, yet far above the old calibration's ≈ 0.09.
BAND_3D = (0.6, 5.0)
BAND_H = (0.4, 4.0)


def _nees_samples(autzen, vienna) -> tuple[np.ndarray, np.ndarray]:
    loc = Localizer(matcher.load("sift"), LocalizerConfig(fix_correlation_time_s=0.0))  # independent poses
    n3, nh = [], []
    for ortho in (autzen, vienna):
        n0, n1, e0, e1 = ortho.bounds_ne
        for fx in ("mild", "harsh"):
            renderer = CameraRenderer(ortho, CAMERA, CameraConfig(effects=effects_preset(fx)), seed=3)
            for i in range(FRAMES):
                rng = rng_for(3, f"test.fixcov/{ortho.name}/{fx}/{i}")
                agl = rng.uniform(100.0, 200.0)
                m = 0.6 * agl + 30.0
                ne = rng.uniform(n0 + m, n1 - m), rng.uniform(e0 + m, e1 - m)
                pos = np.array([ne[0], ne[1], float(ortho.ground_down(*ne)) - agl])
                rpy = (rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), rng.uniform(-math.pi, math.pi))
                rendered = renderer.render(pos, quat_from_euler(*rpy), float(i))
                prior = NavPrior(pos + np.r_[rng.normal(0, 5.0, 2), rng.normal(0, 2.0)],
                                 quat_from_euler(rpy[0], rpy[1], rpy[2] + rng.normal(0, 0.03)),
                                 np.diag([64.0, 64.0, 9.0]), math.radians(4.0))
                fix = loc.localize(rendered.frame, CAMERA, prior, ortho)
                if not isinstance(fix, AbsoluteFix):
                    continue
                d = fix.position_ned - rendered.pose.position_ned
                n3.append(float(d @ np.linalg.solve(fix.cov_position, d)))
                nh.append(float(d[:2] @ np.linalg.solve(fix.cov_position[:2, :2], d[:2])))
    return np.asarray(n3), np.asarray(nh)


@pytest.fixture(scope="module")
def nees(autzen, vienna):
    return _nees_samples(autzen, vienna)


def test_sift_fix_nees_is_consistent(nees):
    n3, nh = nees
    assert len(n3) >= 3 * 4 * FRAMES // 4, f"only {len(n3)} fixes of {4 * FRAMES} frames"
    assert BAND_3D[0] < n3.mean() < BAND_3D[1], (n3.mean(), np.round(n3, 2))
    assert BAND_H[0] < nh.mean() < BAND_H[1], (nh.mean(), np.round(nh, 2))
    # tails: no more than a quarter of the fixes beyond the 99 % bound (χ²(3) 11.34)
    assert (n3 > 11.34).mean() <= 0.25, np.round(n3, 2)


def test_calibration_resolves_per_matcher():
    cfg = LocalizerConfig()
    assert cfg.fix_cov_terms("sift") == FIX_COV_CALIBRATION["sift"]
    assert cfg.fix_cov_terms("litesam") == UNCALIBRATED_FIX_COV  # not measured: conservative
    assert LocalizerConfig(cov_inflation=2.0).fix_cov_terms("sift") == (2.0, FIX_COV_CALIBRATION["sift"][1])
    assert LocalizerConfig(sigma_floor_m=0.0).fix_cov_terms("orb")[1] == 0.0
    with pytest.raises(ConfigError, match="cov_inflation"):
        LocalizerConfig(cov_inflation=0.0)
    with pytest.raises(ConfigError, match="sigma_floor_m"):
        LocalizerConfig(sigma_floor_m=-1.0)


def test_correlation_factor_is_the_ar1_variance_factor():
    rho = math.exp(-1.0 / 0.79)
    assert correlation_factor(1.0, 0.79) == pytest.approx((1 + rho) / (1 - rho))
    assert correlation_factor(1.0, 0.0) == 1.0  # off
    assert correlation_factor(math.inf, 0.79) == 1.0  # no previous fix
    assert correlation_factor(-1.0, 0.79) == 1.0  # a restarted sequence
    assert correlation_factor(1e-9, 0.79) == MAX_CORRELATION_FACTOR
    assert correlation_factor(30.0, 0.79) == pytest.approx(1.0, abs=1e-12)  # decorrelated
    cfg = LocalizerConfig()
    assert cfg.fix_correlation_time("sift") == FIX_CORRELATION_TIME_S["sift"]
    assert cfg.fix_correlation_time("litesam") == UNCALIBRATED_FIX_CORRELATION_TIME_S
    assert LocalizerConfig(fix_correlation_time_s=0.0).fix_correlation_time("sift") == 0.0
    with pytest.raises(ConfigError, match="fix_correlation_time_s"):
        LocalizerConfig(fix_correlation_time_s=-1.0)


def test_consecutive_fixes_are_inflated(autzen):
    """The same frame localized as a sequence: the first fix keeps the single-fix covariance,
    one 1 s later is multiplied by the AR(1) factor, one after a restart (earlier t) is not."""
    loc = Localizer(matcher.load("sift"))
    raw = Localizer(matcher.load("sift"), LocalizerConfig(fix_correlation_time_s=0.0))
    pos = np.array([0.0, 0.0, float(autzen.ground_down(0.0, 0.0)) - 150.0])
    att = quat_from_euler(0.0, 0.0, 0.3)
    renderer = CameraRenderer(autzen, CAMERA, CameraConfig(effects=effects_preset("off")), seed=0)
    prior = NavPrior(pos, att, np.eye(3), math.radians(2.0))
    covs = []
    for t in (10.0, 11.0, 5.0):
        frame = renderer.render(pos, att, t).frame
        fix, ref = loc.localize(frame, CAMERA, prior, autzen), raw.localize(frame, CAMERA, prior, autzen)
        assert isinstance(fix, AbsoluteFix) and isinstance(ref, AbsoluteFix)
        covs.append(fix.cov_position / ref.cov_position)
    g = correlation_factor(1.0, FIX_CORRELATION_TIME_S["sift"])
    np.testing.assert_allclose(covs[0], 1.0)
    np.testing.assert_allclose(covs[1], g)
    np.testing.assert_allclose(covs[2], 1.0)
