"""Relocalization from far-off priors: the search grid, ambiguity, the 400 m case with SIFT."""

from __future__ import annotations

import dataclasses
import math
import time
from types import SimpleNamespace

import cv2
import numpy as np
import pytest

from orthonav import matcher
from orthonav.matcher import FixRejection, Localizer, LocalizerConfig, NavPrior
from orthonav.matcher.crop_localizer import Reject
from orthonav.matcher.localizer import Localization, RejectReason
from orthonav.matcher.relocalize import (
    Candidate,
    Relocalizer,
    RelocalizerConfig,
    _box_meets_ellipse,
    _on_map_box,
    _similarity_inliers,
    _trim_to_ellipse,
)
from orthonav.nav.camera import PinholeCamera, camera_pose, image_to_ground
from orthonav.nav.errors import ConfigError, MatcherError
from orthonav.nav.messages import AbsoluteFix, CameraFrame
from orthonav.nav.rotation import quat_from_euler
from orthonav.sim.camera import CameraConfig, CameraRenderer
from orthonav.sim.effects import EffectsConfig, Jpeg, Photometric, SensorNoise

CAMERA = PinholeCamera(640, 480, 60.0)
EFFECTS = EffectsConfig(
    photometric=Photometric(brightness=0.05, contrast=0.85), noise=SensorNoise(read_sigma=2.0), jpeg=Jpeg(quality=85)
)
AGL = 150.0
SIGMA_400 = 400.0 / 2.5  # a prior 400 m off that claims 3σ = 480 m


@pytest.fixture(scope="module")
def sift() -> matcher.Matcher:
    return matcher.load("sift")


def _render(ortho, ne, rpy, seed=7, agl=AGL):
    renderer = CameraRenderer(ortho, CAMERA, CameraConfig(effects=EFFECTS), seed=seed)
    down = float(ortho.ground_down(*ne)) - agl
    return renderer.render(np.array([ne[0], ne[1], down]), quat_from_euler(*rpy), 1.0)


def _far_prior(truth_ned, rpy, offset_ne, sigma_h, dyaw=0.04, dz=4.0):
    pos = np.r_[np.asarray(truth_ned[:2]) + offset_ne, truth_ned[2] + dz]
    att = quat_from_euler(rpy[0], rpy[1], rpy[2] + dyaw)
    return NavPrior(pos, att, np.diag([sigma_h**2, sigma_h**2, 5.0**2]), math.radians(5.0))


def _offset(distance, bearing_deg):
    a = math.radians(bearing_deg)
    return distance * np.array([math.cos(a), math.sin(a)])


# -- the search grid ----------------------------------------------------------------------------
def test_windows_cover_the_uncertainty_region_and_skip_off_map(autzen, sift):
    """Every camera position inside the prior's 3σ ellipse whose footprint is on the map has its
    whole footprint inside one scored window; windows off the map are skipped, not errors."""
    reloc = Relocalizer(sift)
    n0, n1, e0, e1 = autzen.bounds_ne
    rpy = (0.03, -0.02, 0.7)
    # Prior near the south-west corner, elongated north-south: much of the ellipse is off the map.
    prior = NavPrior([n0 + 100.0, e0 + 80.0, -AGL], quat_from_euler(*rpy), np.diag([200.0**2, 90.0**2, 25.0]))
    windows, skipped = reloc.plan(CAMERA, prior, autzen)
    assert windows and skipped > 0
    need = reloc.config.min_footprint_on_map * grid_footprint(autzen, prior)
    assert all(w.on_map * np.prod(w.size) * w.gsd**2 >= need for w in windows)
    grid = reloc.grid(CAMERA, prior, autzen)
    assert len(windows) + skipped == grid.n_cells
    assert all(w.size[0] <= grid.size[0] and w.size[1] <= grid.size[1] for w in windows)
    assert any(np.prod(w.size) < np.prod(grid.size) for w in windows)  # cores cut to the ellipse

    rng = np.random.default_rng(1)
    u = rng.uniform(-1, 1, (3000, 2))
    u = u[np.linalg.norm(u, axis=1) <= 1.0] * 3.0  # inside the 3σ disc, then through the covariance
    positions = prior.position_ned[:2] + u @ np.linalg.cholesky(prior.cov_position[:2, :2]).T
    checked = 0
    for ne in positions:
        pose = camera_pose(CAMERA, np.r_[ne, prior.position_ned[2]], prior.attitude)
        corners = image_to_ground(CAMERA, pose, np.array([[0, 0], [640, 0], [640, 480], [0, 480]], float), 0.0)
        if not np.all(autzen.contains(corners[:, 0], corners[:, 1])):
            continue
        checked += 1
        assert any(_inside_window(w, corners, autzen) for w in windows), ne
    assert checked > 200


def grid_footprint(ortho, prior):
    return Relocalizer(matcher.load("orb")).grid(CAMERA, prior, ortho).footprint_m2


def _inside_window(window, corners_ne, ortho):
    m = np.linalg.inv(ortho.crop_transform(window.center_ne, window.heading, window.gsd, window.size))
    px = corners_ne @ m[:2, :2].T + m[:2, 2]
    return bool(np.all((px >= 0) & (px <= window.size)))


def test_window_count_grows_with_the_searched_area(autzen, sift):
    # fine windows (small GSD, small side) so even the 50 m prior needs more than one
    reloc = Relocalizer(sift, RelocalizerConfig(search_frame_px=192, window_px=512))
    rpy = (0.0, 0.0, 0.3)
    counts = []
    for sigma in (50.0, 100.0, 200.0):
        prior = NavPrior([0.0, 0.0, -AGL], quat_from_euler(*rpy), np.diag([sigma**2, sigma**2, 25.0]))
        counts.append(len(reloc.plan(CAMERA, prior, autzen)[0]))
    assert counts[0] < counts[1] < counts[2]
    # ~ area / core area until the map edge caps it: 4x the area gives well over 2x the windows
    # (away from the one-window floor of the smallest prior)
    assert counts[2] >= 2 * counts[1]


@pytest.mark.parametrize("seed", range(4))
def test_box_meets_ellipse_matches_brute_force(seed):
    rng = np.random.default_rng(seed)
    for _ in range(60):
        a = rng.normal(size=(2, 2))
        cov = a @ a.T + 0.05 * np.eye(2)
        center, half = rng.uniform(-4, 4, 2), rng.uniform(0.1, 1.5, 2)
        g = np.stack(np.meshgrid(np.linspace(-1, 1, 81), np.linspace(-1, 1, 81)), -1).reshape(-1, 2) * half + center
        d2 = np.einsum("ij,jk,ik->i", g, np.linalg.inv(cov), g)
        brute = bool(np.any(d2 <= 9.0))
        exact = _box_meets_ellipse(center, half, cov, 3.0)
        if brute:  # the sampled box meets the ellipse, so the exact test must say so
            assert exact
        elif exact:  # exact says yes, grid says no: only possible by a hair
            assert d2.min() <= 9.0 * 1.2


@pytest.mark.parametrize("seed", range(4))
def test_cores_are_trimmed_to_the_ellipse(seed):
    """The trimmed core holds every point of core ∩ ellipse (so coverage is kept) and is not
    much larger than their bounding box; a core inside the ellipse is left whole."""
    rng = np.random.default_rng(seed)
    trimmed_some = False
    for _ in range(60):
        a = rng.normal(size=(2, 2))
        cov = a @ a.T + 0.05 * np.eye(2)
        center, half = rng.uniform(-4, 4, 2), rng.uniform(0.1, 1.5, 2)
        if not _box_meets_ellipse(center, half, cov, 3.0):
            continue
        g = np.stack(np.meshgrid(np.linspace(-1, 1, 161), np.linspace(-1, 1, 161)), -1).reshape(-1, 2) * half + center
        inside = g[np.einsum("ij,jk,ik->i", g, np.linalg.inv(cov), g) <= 9.0]
        c, h = _trim_to_ellipse(center, half, cov, 3.0)
        assert np.all(h <= half + 1e-9) and np.all(np.abs(c - center) <= half - h + 1e-9)  # within the core
        if len(inside) == 0:
            continue
        assert np.all(np.abs(inside - c) <= h + 1e-6)
        step = 2 * half / 160
        assert np.all(c - h >= inside.min(axis=0) - step - 1e-3) and np.all(c + h <= inside.max(axis=0) + step + 1e-3)
        trimmed_some |= bool(np.any(h < 0.9 * half))
    assert trimmed_some
    c, h = _trim_to_ellipse(np.zeros(2), np.array([0.5, 0.5]), np.eye(2), 3.0)
    np.testing.assert_allclose(h, [0.5, 0.5], atol=1e-6)
    np.testing.assert_allclose(c, [0.0, 0.0], atol=1e-6)
    box = (np.array([10.0, 0.0]), np.array([1.0, 1.0]))
    for cov in (np.eye(2), np.diag([4.0, 0.0])):  # no overlap; a degenerate prior: the box is kept
        c, h = _trim_to_ellipse(*box, cov, 3.0)
        np.testing.assert_array_equal(c, box[0])
        np.testing.assert_array_equal(h, box[1])


# -- relocalization ---------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("ne", "rpy", "bearing"),
    [((-300.0, 150.0), (0.04, -0.03, 2.2), 20.0), ((-520.0, -200.0), (-0.05, 0.02, -0.9), 200.0)],
)
def test_400m_prior_is_relocalized_within_5m_with_sift(autzen, sift, ne, rpy, bearing):
    """Through the Localizer: a 400 m-off prior (3σ 480 m) dispatches to the search. The second
    case puts the prior 400 m south-south-west of a frame near the south edge: off the map."""
    rendered = _render(autzen, ne, rpy)
    truth = rendered.pose.position_ned
    prior = _far_prior(truth, rpy, _offset(400.0, bearing), SIGMA_400)
    loc = Localizer(sift, LocalizerConfig(latency_s=0.25))
    assert loc.needs_search(CAMERA, prior, autzen)
    out = loc.localize_detailed(rendered.frame, CAMERA, prior, autzen)
    fix = out.result
    assert isinstance(fix, AbsoluteFix), fix
    err = fix.position_ned - truth
    assert np.linalg.norm(err[:2]) < 5.0 and abs(err[2]) < 5.0, err
    sigma = np.sqrt(np.diag(fix.cov_position))
    assert np.all(np.abs(err) < 4.0 * sigma + 0.5), (err, sigma)
    assert fix.t_arrival == pytest.approx(1.25)
    search = out.search
    assert search is not None and len(search.windows) >= 2 and search.candidates
    best = search.candidates[0]
    assert np.linalg.norm(best.position_ne - truth[:2]) < 3.0 * search.search_gsd + 5.0
    assert {"search_windows", "search_match", "refine", "total"} <= set(out.timings)
    assert search.refine_runs == 1  # the candidate was good: no follow
    if bearing == 200.0:
        assert not autzen.contains(*prior.position_ned[:2]) and search.n_skipped > 0


def test_400m_prior_is_relocalized_with_litesams_coarse_search(autzen):
    """LiteSAM scores the windows with its coarse level (cell centres, a similarity fit with the
    threshold widened by a cell) and refines with the full network."""
    lite = matcher.load("litesam")
    assert lite.search_point_error_px == 8.0
    ne, rpy = (-300.0, 150.0), (0.04, -0.03, 2.2)
    rendered = _render(autzen, ne, rpy, agl=75.0)
    truth = rendered.pose.position_ned
    prior = _far_prior(truth, rpy, _offset(400.0, 20.0), SIGMA_400)
    out = Relocalizer(lite).relocalize_detailed(rendered.frame, CAMERA, prior, autzen)
    assert isinstance(out.result, AbsoluteFix), out.result
    assert np.linalg.norm(out.result.position_ned[:2] - truth[:2]) < 5.0
    best = out.candidates[0]
    assert np.linalg.norm(best.position_ne - truth[:2]) < 3.0 * out.search_gsd + 5.0
    assert best.score >= 3 * RelocalizerConfig().min_candidate_inliers
    assert len(out.candidates) == 1 or out.candidates[1].score < 0.5 * best.score  # a clear winner


def test_edge_windows_are_matched_only_where_the_map_is():
    valid = np.zeros((768, 768), bool)
    valid[500:, 100:300] = True  # the map's corner in the window's bottom left
    # grown to whole 32 px blocks around it, inside the window
    assert _on_map_box(valid, (96, 128)) == ((480, 768), (88, 312))
    valid[:] = False
    valid[700:, 10:40] = True  # a sliver: grown to the frame's size, kept inside the window
    assert _on_map_box(valid, (96, 128)) == ((672, 768), (0, 128))
    valid[:] = True
    assert _on_map_box(valid, (96, 128)) == ((0, 768), (0, 768))


def test_similarity_fit_recovers_rotation_scale_and_shift():
    rng = np.random.default_rng(3)
    src = rng.uniform(0, 128, (60, 2))
    a = 1.1 * np.array([[np.cos(0.2), -np.sin(0.2)], [np.sin(0.2), np.cos(0.2)]])
    dst = src @ a.T + [300.0, 200.0] + rng.uniform(-4, 4, src.shape)  # cell quantization
    dst[:15] = rng.uniform(0, 768, (15, 2))  # outliers
    hom, inliers = _similarity_inliers(src, dst, 12.0, 12)
    assert np.allclose(hom[:2, :2], a, atol=0.03) and np.allclose(hom[:2, 2], [300, 200], atol=4.0)
    assert inliers[15:].all() and inliers[:15].sum() <= 1
    with pytest.raises(Reject):
        _similarity_inliers(src[:10], rng.uniform(0, 768, (10, 2)), 12.0, 12)


def test_search_gsd_is_capped_relative_to_the_map(autzen, sift):
    """From 400 m up a 128 px frame would be 4.5 m/px; the cap keeps it at 3x the map's."""
    prior = NavPrior([0.0, 0.0, -400.0], quat_from_euler(0.0, 0.0, 0.3), np.diag([300.0**2, 300.0**2, 25.0]))
    grid = Relocalizer(sift).grid(CAMERA, prior, autzen)
    assert grid.gsd == pytest.approx(3.0 * autzen.gsd)
    free = Relocalizer(sift, RelocalizerConfig(max_search_gsd_ratio=100.0)).grid(CAMERA, prior, autzen)
    assert free.gsd > 4.0 * autzen.gsd


def test_search_resolution_is_the_matchers_unless_configured(autzen, sift):
    prior = NavPrior([0.0, 0.0, -75.0], quat_from_euler(0.0, 0.0, 0.3), np.diag([200.0**2, 200.0**2, 25.0]))
    class Coarse:
        search_frame_px = 128

        def match(self, a, b):
            return sift.match(a, b)

    assert sift.search_frame_px == 192 and matcher.load("litesam", weights="random").search_frame_px == 128
    fine_gsd = Relocalizer(sift).grid(CAMERA, prior, autzen).gsd  # ~0.45 m/px: the frame's long side is 192 px
    assert fine_gsd > autzen.gsd and Relocalizer(Coarse()).grid(CAMERA, prior, autzen).gsd == pytest.approx(fine_gsd * 192 / 128)
    fixed = Relocalizer(Coarse(), RelocalizerConfig(search_frame_px=160)).grid(CAMERA, prior, autzen)
    assert fixed.gsd == pytest.approx(fine_gsd * 192 / 160)
    bad = Coarse()
    bad.search_frame_px = 8
    with pytest.raises(ConfigError, match="search_frame_px"):
        Relocalizer(bad).grid(CAMERA, prior, autzen)


class _NeedsPixels:
    """A matcher whose search pass finds nothing in a frame shrunk below 160 px (like LiteSAM's
    coarse level under clouds at 128 px) and is SIFT otherwise."""

    search_frame_px = 128

    def __init__(self, sift):
        self.sift, self.search_sizes = sift, []

    def match(self, a, b):
        return self.sift.match(a, b)

    def search_match(self, a, b):
        self.search_sizes.append(max(a.shape))
        if max(a.shape) < 160:
            return matcher.Matches(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0))
        return self.sift.match(a, b)


def test_no_candidate_is_searched_again_with_the_larger_retry_frame(autzen, sift):
    ne, rpy = (-300.0, 150.0), (0.04, -0.03, 2.2)
    rendered = _render(autzen, ne, rpy, agl=75.0)  # at 150 m the 3x-map GSD cap already makes the frame 192 px
    truth = rendered.pose.position_ned
    prior = _far_prior(truth, rpy, _offset(400.0, 20.0), SIGMA_400)
    m = _NeedsPixels(sift)
    out = Relocalizer(m).relocalize_detailed(rendered.frame, CAMERA, prior, autzen)
    assert isinstance(out.result, AbsoluteFix), out.result
    assert np.linalg.norm(out.result.position_ned[:2] - truth[:2]) < 5.0
    assert out.passes == 2 and out.search_frame_px == 192 and sorted(set(m.search_sizes)) == [128, 192]
    first = Relocalizer(m).grid(CAMERA, prior, autzen)
    assert out.search_gsd == pytest.approx(first.gsd * 128 / 192)  # the windows reported are the retry's
    n_first = len(Relocalizer(m).plan(CAMERA, prior, autzen)[0])
    assert len(m.search_sizes) == n_first + len(out.windows)  # each pass scored its own windows once
    # Off: the first pass's rejection stands.
    off = Relocalizer(m, RelocalizerConfig(retry_frame_px=None)).relocalize_detailed(rendered.frame, CAMERA, prior, autzen)
    assert isinstance(off.result, FixRejection) and off.result.reason == RejectReason.NO_CANDIDATE
    assert off.passes == 1 and off.search_frame_px == 128 and "px search frame" not in off.result.detail
    # Both passes empty: one rejection naming both frame sizes, times summed over the passes.
    blank = CameraFrame(2.0, np.full((480, 640), 128, np.uint8))
    both = Relocalizer(m).relocalize_detailed(blank, CAMERA, prior, autzen)
    assert both.result.reason == RejectReason.NO_CANDIDATE and both.passes == 2
    assert "128 px search frame" in both.result.detail and "with 192 px" in both.result.detail
    assert both.timings["search_match"] > 0 and both.timings["total"] >= both.timings["search_match"]


class _Slow(_NeedsPixels):
    def search_match(self, a, b):
        time.sleep(0.01)
        return super().search_match(a, b)


def test_retry_times_add_up_and_only_no_candidate_is_retried(autzen, sift):
    blank = CameraFrame(2.0, np.full((480, 640), 128, np.uint8))
    prior = NavPrior([-300.0, 150.0, -75.0], quat_from_euler(0, 0, 0.3), np.diag([SIGMA_400**2, SIGMA_400**2, 25.0]))
    m = _Slow(sift)
    out = Relocalizer(m).relocalize_detailed(blank, CAMERA, prior, autzen)
    assert out.passes == 2 and len(m.search_sizes) > len(out.windows)
    assert out.timings["search_match"] >= 0.01 * len(m.search_sizes)  # both passes' matching, not the last one's
    # A retry that cannot be laid out (too many windows at the finer GSD) leaves the first pass's reason.
    n_first = len(Relocalizer(m).plan(CAMERA, prior, autzen)[0])
    assert len(out.windows) > n_first
    capped = Relocalizer(m, RelocalizerConfig(max_windows=n_first)).relocalize_detailed(blank, CAMERA, prior, autzen)
    assert capped.result.reason == RejectReason.NO_CANDIDATE and "192 px retry was not run" in capped.result.detail
    assert capped.passes == 1 and capped.search_frame_px == 128 and len(capped.windows) == n_first

    class Ambiguous(Relocalizer):
        checks = 0

        def _check_candidates(self, candidates):
            Ambiguous.checks += 1
            raise Reject(RejectReason.AMBIGUOUS, "two places")

    amb = Ambiguous(_NeedsPixels(sift)).relocalize_detailed(blank, CAMERA, prior, autzen)
    assert amb.result.reason == RejectReason.AMBIGUOUS and amb.result.detail == "two places"
    assert Ambiguous.checks == 1 and amb.passes == 1  # a repeated texture is no resolution problem


def test_no_retry_where_it_would_not_search_finer(autzen, sift):
    blank = CameraFrame(2.0, np.full((480, 640), 128, np.uint8))
    prior = NavPrior([-300.0, 150.0, -AGL], quat_from_euler(0, 0, 0.3), np.diag([SIGMA_400**2, SIGMA_400**2, 25.0]))
    # SIFT searches at 192 px already; a GSD capped at the map's is the same at 128 and 192 px.
    assert Relocalizer(sift).relocalize_detailed(blank, CAMERA, prior, autzen).passes == 1
    capped = Relocalizer(_NeedsPixels(sift), RelocalizerConfig(max_search_gsd_ratio=1.0))
    assert capped.grid(CAMERA, prior, autzen).gsd == pytest.approx(autzen.gsd)
    out = capped.relocalize_detailed(blank, CAMERA, prior, autzen)
    assert out.passes == 1 and out.result.reason == RejectReason.NO_CANDIDATE and "192 px" not in out.result.detail


def test_a_matcher_without_a_search_pass_searches_with_match(autzen):
    class Plain:  # the Localizer takes any object with match()
        def __init__(self):
            self.sift = matcher.load("sift")

        def match(self, a, b):
            return self.sift.match(a, b)

    ne, rpy = (-300.0, 150.0), (0.04, -0.03, 2.2)
    rendered = _render(autzen, ne, rpy)
    prior = _far_prior(rendered.pose.position_ned, rpy, _offset(400.0, 20.0), SIGMA_400)
    fix = Relocalizer(Plain()).relocalize(rendered.frame, CAMERA, prior, autzen)
    assert isinstance(fix, AbsoluteFix), fix
    bad = Plain()
    bad.search_point_error_px = -1.0
    with pytest.raises(ConfigError, match="search_point_error_px"):
        Relocalizer(bad).relocalize(rendered.frame, CAMERA, prior, autzen)


def test_a_refine_that_lands_off_its_candidate_is_followed_and_confirmed(autzen, sift):
    """A candidate is only where to look: the refine's crop holds the footprint ± 3σ, and a
    full-resolution match that lands 40 m away (8σ of the candidate) is re-run centred there
    and taken when it lands there again; without the follow it is rejected, and the gate
    against the search's own prior still holds."""
    ne, rpy = (-300.0, 150.0), (0.04, -0.03, 2.2)
    rendered = _render(autzen, ne, rpy)
    truth = rendered.pose.position_ned
    prior = _far_prior(truth, rpy, _offset(400.0, 20.0), SIGMA_400)
    reloc = Relocalizer(sift)
    off = truth[:2] + _offset(40.0, 70.0)
    out, runs = reloc._refine_at(rendered.frame, CAMERA, prior, autzen, off, 5.0)
    assert runs == 2
    assert isinstance(out.result, AbsoluteFix), out.result
    assert np.linalg.norm(out.result.position_ned[:2] - truth[:2]) < 5.0
    crop = out.crop
    centre = crop.pixel_to_ne[:2, :2] @ (np.array(crop.image.shape[1::-1]) / 2.0) + crop.pixel_to_ne[:2, 2]
    assert np.linalg.norm(centre - off) > 30.0  # the fix is the second refine's, not the candidate's crop
    once = Localizer(sift, gate_prior=False).localize_detailed(rendered.frame, CAMERA, _tight(prior, off), autzen)
    assert out.timings["match"] > once.timings["match"]  # summed over the two runs

    # The second run must land where the first did: here it is sent 50 m on (a refine whose
    # every run moves is no fix).
    first = once.result
    rej = _refine_after(reloc, _with_vehicle(once, first.position_ned[:2] + _offset(50.0, 160.0)),
                        rendered.frame, prior, autzen, off)
    assert isinstance(rej, FixRejection) and rej.reason == RejectReason.IMPLAUSIBLE, rej
    assert "re-run centred there, the fix moved" in rej.detail and "of the two fixes" in rej.detail
    # A first run that lands where the map ends: the re-run's own rejection, reason and all.
    east = autzen.bounds_ne[3] + 200.0  # beyond the east edge, 2.5σ from the prior
    rej = _refine_after(reloc, _with_vehicle(once, np.array([prior.position_ned[0], east])), rendered.frame, prior, autzen, off)
    assert isinstance(rej, FixRejection) and rej.reason == RejectReason.OFF_MAP, rej
    assert rej.detail.startswith("the refine landed") and "re-run centred there: only" in rej.detail

    narrow = _far_prior(truth, rpy, _offset(400.0, 20.0), 20.0)  # 400 m off, claims 3σ = 60 m
    gated, runs = reloc._refine_at(rendered.frame, CAMERA, narrow, autzen, truth[:2], 5.0)
    assert runs == 1
    assert isinstance(gated.result, FixRejection) and gated.result.reason == RejectReason.IMPLAUSIBLE
    assert "m from the prior (" in gated.result.detail, gated.result


def _tight(prior, ne, sigma=5.0):
    return NavPrior(np.r_[ne, prior.position_ned[2]], prior.attitude, np.diag([sigma**2, sigma**2, prior.cov_position[2, 2]]),
                    prior.heading_sigma_rad)


def _refine_after(reloc, first, frame, prior, ortho, at):
    """`reloc._refine_at`'s result when its first localize call returns `first` (the re-run is real)."""
    real = reloc.localizer.localize_detailed
    calls = iter([first, None])
    reloc.localizer.localize_detailed = lambda *a: next(calls) or real(*a)
    try:
        return reloc._refine_at(frame, CAMERA, prior, ortho, at, 5.0)[0].result
    finally:
        del reloc.localizer.localize_detailed


def _with_vehicle(loc, ne):
    """`loc` claiming the vehicle (and camera) at `ne`: a first refine that landed there."""
    fix = loc.result
    pos = np.r_[ne, fix.position_ned[2]]
    return dataclasses.replace(loc, result=dataclasses.replace(fix, position_ned=pos),
                               vehicle_position_ned=np.r_[ne, loc.vehicle_position_ned[2]])


def test_the_localizers_prior_gate_can_be_left_to_the_caller(autzen, sift):
    """`gate_prior=False` (the relocalizer's refine) keeps a good fix 40 m from a 5 m prior."""
    ne, rpy = (-300.0, 150.0), (0.04, -0.03, 2.2)
    rendered = _render(autzen, ne, rpy)
    truth = rendered.pose.position_ned
    prior = _far_prior(truth, rpy, _offset(40.0, 70.0), 5.0)
    gated = Localizer(sift).localize(rendered.frame, CAMERA, prior, autzen)
    assert isinstance(gated, FixRejection) and gated.reason == RejectReason.IMPLAUSIBLE and "gate 5.0" in gated.detail
    free = Localizer(sift, gate_prior=False).localize(rendered.frame, CAMERA, prior, autzen)
    assert isinstance(free, AbsoluteFix) and np.linalg.norm(free.position_ned[:2] - truth[:2]) < 5.0
    with pytest.raises(ConfigError, match="gate_prior"):
        Localizer(sift, gate_prior="no")


def test_relocalizer_is_deterministic(autzen, sift):
    ne, rpy = (250.0, -120.0), (0.02, 0.03, -2.5)
    rendered = _render(autzen, ne, rpy)
    prior = _far_prior(rendered.pose.position_ned, rpy, _offset(200.0, 120.0), 90.0)
    reloc = Relocalizer(sift)
    a, b = reloc.relocalize(rendered.frame, CAMERA, prior, autzen), reloc.relocalize(rendered.frame, CAMERA, prior, autzen)
    assert isinstance(a, AbsoluteFix), a
    np.testing.assert_array_equal(a.position_ned, b.position_ned)
    assert np.linalg.norm(a.position_ned[:2] - rendered.pose.position_ned[:2]) < 5.0


def _twin(autzen, blur_px: float = 0.0):
    """Autzen with its west half copied onto the east half (Gaussian-blurred by `blur_px` map
    pixels), a frame over the west copy and a prior midway between the copies (3σ 420 m: both
    in the region); returns (twin map, frame, prior, truth NED, east shift of the copy in m)."""
    rgb = autzen.rgb.copy()
    half = rgb.shape[1] // 2
    rgb[:, half : 2 * half] = cv2.GaussianBlur(rgb[:, :half], (0, 0), blur_px) if blur_px > 0 else rgb[:, :half]
    twin = autzen.with_image(rgb)
    shift_e = float(np.linalg.norm(twin.px_to_ne([[half, 0]])[0] - twin.px_to_ne([[0, 0]])[0]))
    ne, rpy = (100.0, -250.0), (0.02, -0.02, 0.4)
    rendered = _render(twin, ne, rpy)
    truth = rendered.pose.position_ned
    return twin, rendered.frame, _far_prior(truth, rpy, np.array([0.0, shift_e / 2]), 140.0), truth, shift_e


def test_repeated_texture_is_ambiguous(autzen, sift):
    """The frame is found twice, 473 m apart, and the two places still score alike at full resolution."""
    twin, frame, prior, truth, shift_e = _twin(autzen)
    result = Relocalizer(sift).relocalize_detailed(frame, CAMERA, prior, twin)
    rej = result.result
    assert isinstance(rej, FixRejection) and rej.reason == RejectReason.AMBIGUOUS, rej
    assert "at the search GSD two places" in rej.detail and "at full resolution two places 473 m apart score alike" in rej.detail
    assert result.tied == 2 and 2 <= result.refine_runs <= 4  # both places refined (each once, or twice: followed)
    a, b = result.candidates[:2]
    assert abs(abs(a.position_ne[1] - b.position_ne[1]) - shift_e) < 10.0
    # Without the full-resolution comparison the coarse tie is rejected as it stands, nothing refined.
    coarse = Relocalizer(sift, RelocalizerConfig(resolve_candidates=1)).relocalize_detailed(frame, CAMERA, prior, twin)
    assert coarse.result.reason == RejectReason.AMBIGUOUS and coarse.result.detail.startswith("two places 473 m apart")
    assert coarse.tied == 0 and coarse.refine_runs == 0
    # The same frame and prior on the real map is not ambiguous.
    fix = Relocalizer(sift).relocalize(frame, CAMERA, prior, autzen)
    assert isinstance(fix, AbsoluteFix) and np.linalg.norm(fix.position_ned[:2] - truth[:2]) < 5.0


def test_a_coarse_tie_is_broken_at_full_resolution(autzen, sift):
    """A copy blurred by 1.5 map px still ties at the search GSD (SIFT: 187 vs 163 inliers, over
    ambiguity_ratio 0.8) but not at the frame's: the true place is taken, after both refines."""
    twin, frame, prior, truth, shift_e = _twin(autzen, blur_px=1.5)
    result = Relocalizer(sift).relocalize_detailed(frame, CAMERA, prior, twin)
    a, b = result.candidates[:2]
    assert b.score >= 0.8 * a.score and abs(abs(a.position_ne[1] - b.position_ne[1]) - shift_e) < 10.0
    fix = result.result
    assert isinstance(fix, AbsoluteFix), fix
    assert np.linalg.norm(fix.position_ned[:2] - truth[:2]) < 5.0
    assert result.tied == 2 and result.refine_runs == 2
    # resolve_candidates 1: the same tie is a rejection.
    coarse = Relocalizer(sift, RelocalizerConfig(resolve_candidates=1)).relocalize(frame, CAMERA, prior, twin)
    assert isinstance(coarse, FixRejection) and coarse.reason == RejectReason.AMBIGUOUS


def _fix_at(ne, inliers):
    fix = AbsoluteFix(1.0, np.array([ne[0], ne[1], -75.0]), np.diag([0.5, 0.5, 1.0]), 1.2, n_matches=inliers + 10,
                      n_inliers=inliers)
    return Localization(fix, {"match": 0.25})


def _rejected_as(reason):
    return Localization(FixRejection(1.0, reason, f"{reason.value} here", 40, 7), {"match": 0.25})


@pytest.mark.parametrize(
    "refines, expect",
    [
        # the coarse ranking was wrong: the second place refines far better (seed-1 Vienna frame 2's pattern)
        ([_fix_at((0, 64), 80), _fix_at((0, 0), 455)], (0.0, 0.0)),
        # both refines land on one place: no tie left
        ([_fix_at((0, 3), 295), _fix_at((0, 0), 282)], (0.0, 3.0)),
        # the rival does not hold up at full resolution
        ([_fix_at((0, 0), 317), _rejected_as(RejectReason.TOO_FEW_INLIERS)], (0.0, 0.0)),
        ([_rejected_as(RejectReason.DEGENERATE_GEOMETRY), _fix_at((0, 300), 90)], (0.0, 300.0)),
        # still alike at full resolution, none refines, a rival that could not be looked at: AMBIGUOUS
        ([_fix_at((0, 0), 300), _fix_at((0, 400), 260)], "at full resolution two places 400 m apart score alike"),
        ([_rejected_as(RejectReason.TOO_FEW_INLIERS), _rejected_as(RejectReason.TOO_FEW_MATCHES)],
         "none of the 2 refined at full resolution (the best: too_few_inliers here)"),
        ([_fix_at((0, 0), 400), _rejected_as(RejectReason.OFF_MAP)], "could not be checked at full resolution (off_map"),
    ],
)
def test_the_tie_break_rule(sift, refines, expect):
    """`_resolve` on two tied places with given full-resolution outcomes (the pipeline itself: the twin-map tests)."""
    class Canned(Relocalizer):
        def _refine_at(self, frame, camera, prior, ortho, position_ne, sigma):
            return refines[int(position_ne[1] > 100)], 1

    tied = [Candidate(np.array([0.0, 0.0]), 14, 30, 0, 0.0, 1.0), Candidate(np.array([0.0, 330.0]), 12, 20, 1, 0.0, 1.0)]
    loc, runs = Canned(sift)._resolve(None, CAMERA, None, None, tied, SimpleNamespace(gsd=0.9))
    assert runs == 2 and loc.timings["match"] == pytest.approx(0.5)  # both refines, their timings summed
    if isinstance(expect, str):
        assert isinstance(loc.result, FixRejection) and loc.result.reason == RejectReason.AMBIGUOUS
        assert loc.result.detail.startswith("at the search GSD two places 330 m apart score alike: 14 inliers")
        assert expect in loc.result.detail, loc.result.detail
    else:
        assert isinstance(loc.result, AbsoluteFix) and tuple(loc.result.position_ned[:2]) == expect


def test_blank_frame_has_no_candidate(autzen, sift):
    frame = CameraFrame(3.0, np.full((480, 640), 128, np.uint8))
    prior = NavPrior([0.0, 0.0, -AGL], quat_from_euler(0, 0, 0), np.diag([100.0**2, 100.0**2, 25.0]))
    result = Localizer(sift).localize(frame, CAMERA, prior, autzen)
    assert isinstance(result, FixRejection) and result.reason == RejectReason.NO_CANDIDATE, result
    assert "no search window matched" in result.detail and result.t == 3.0 and "total" in result.timings


def test_region_off_the_map_and_too_large_regions_are_rejected(autzen, sift):
    frame = CameraFrame(0.0, np.full((480, 640), 128, np.uint8))
    far = NavPrior([5000.0, 0.0, -AGL], quat_from_euler(0, 0, 0), np.diag([300.0**2, 300.0**2, 25.0]))
    result = Relocalizer(sift).relocalize(frame, CAMERA, far, autzen)
    assert isinstance(result, FixRejection) and result.reason == RejectReason.OFF_MAP and "does not reach the map" in result.detail
    big = NavPrior([0.0, 0.0, -AGL], quat_from_euler(0, 0, 0), np.diag([300.0**2, 300.0**2, 25.0]))
    result = Relocalizer(sift, RelocalizerConfig(max_windows=3)).relocalize(frame, CAMERA, big, autzen)
    assert isinstance(result, FixRejection) and result.reason == RejectReason.SEARCH_TOO_LARGE and "max_windows 3" in result.detail


def test_dispatch_only_when_the_region_outgrows_a_crop(autzen, sift):
    att = quat_from_euler(0, 0, 0)
    small = NavPrior([0.0, 0.0, -AGL], att, np.diag([20.0**2, 20.0**2, 25.0]))
    big = NavPrior([0.0, 0.0, -AGL], att, np.diag([150.0**2, 150.0**2, 25.0]))
    loc = Localizer(sift)
    assert not loc.needs_search(CAMERA, small, autzen) and loc.needs_search(CAMERA, big, autzen)
    # With relocalize off the one crop is coarsened as before (no search report).
    frame = CameraFrame(0.0, np.full((480, 640), 128, np.uint8))
    out = Localizer(sift, LocalizerConfig(relocalize=False)).localize_detailed(frame, CAMERA, big, autzen)
    assert out.search is None and isinstance(out.result, FixRejection)


@pytest.mark.parametrize(
    ("field", "value"),
    [("window_px", 10), ("search_frame_px", 16.5), ("ambiguity_ratio", 1.5), ("ambiguity_distance_m", 0.0),
     ("resolve_candidates", 0),
     ("max_scale_ratio", 0.9), ("refine_candidates", 0), ("min_footprint_on_map", -0.1), ("max_search_gsd_ratio", 0.5),
     ("retry_frame_px", 16), ("retry_frame_px", 192.0), ("retry_frame_px", True),
     ("max_search_gsd_ratio", True)],
)
def test_bad_relocalizer_config_names_the_field(field, value):
    with pytest.raises(ConfigError, match=rf"relocalizer\.{field}"):
        RelocalizerConfig(**{field: value})


def test_bad_arguments_raise(autzen, sift):
    with pytest.raises(ConfigError, match=r"relocalizer\.config"):
        Relocalizer(sift, {"window_px": 512})
    with pytest.raises(ConfigError, match=r"localizer\.matcher"):
        Relocalizer("sift")
    with pytest.raises(MatcherError, match=r"localize\.prior"):
        Relocalizer(sift).relocalize(CameraFrame(0.0, np.zeros((480, 640), np.uint8)), CAMERA, None, autzen)
    with pytest.raises(ConfigError, match=r"localizer\.relocalize"):
        LocalizerConfig(relocalize="yes")


def test_prior_just_off_the_map_still_gets_a_fix_from_one_crop(autzen, sift):
    """A prior 50 m beyond the south edge whose crop is still mostly on the map: no search, and
    no off-map rejection (the terrain under the nearest map point is used)."""
    n0 = autzen.bounds_ne[0]
    rpy = (0.02, 0.01, 0.3)
    rendered = _render(autzen, (n0 + 60.0, 100.0), rpy)
    prior = _far_prior(rendered.pose.position_ned, rpy, np.array([-110.0, 0.0]), 40.0)
    assert not autzen.contains(*prior.position_ned[:2])
    loc = Localizer(sift)
    assert not loc.needs_search(CAMERA, prior, autzen)
    out = loc.localize_detailed(rendered.frame, CAMERA, prior, autzen)
    assert out.search is None and isinstance(out.result, AbsoluteFix), out.result
    assert np.linalg.norm(out.result.position_ned[:2] - rendered.pose.position_ned[:2]) < 2.0


def test_one_crop_mostly_off_the_map_falls_back_to_searching_its_on_map_part(autzen, sift):
    """A frame 50 m inside the south edge at 80 m AGL, its 3σ-150 m prior 135 m further south:
    the one crop is 73 % off the map (rejected off_map without relocalization), but the frame
    lies in the part on the map, so searching that part finds it."""
    n0 = autzen.bounds_ne[0]
    rpy = (0.01, -0.02, 0.0)
    rendered = _render(autzen, (n0 + 50.0, -150.0), rpy, agl=80.0)
    prior = _far_prior(rendered.pose.position_ned, rpy, np.array([-135.0, 0.0]), 50.0)
    loc = Localizer(sift)
    assert not loc.needs_search(CAMERA, prior, autzen)
    one_crop = Localizer(sift, LocalizerConfig(relocalize=False)).localize(rendered.frame, CAMERA, prior, autzen)
    assert isinstance(one_crop, FixRejection) and one_crop.reason == RejectReason.OFF_MAP
    out = loc.localize_detailed(rendered.frame, CAMERA, prior, autzen)
    assert out.search is not None and isinstance(out.result, AbsoluteFix), out.result
    assert np.linalg.norm(out.result.position_ned[:2] - rendered.pose.position_ned[:2]) < 5.0
