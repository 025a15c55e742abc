"""Matching under an unknown heading error (and scale): try turns and zooms, keep what matches.

A matcher whose features are not rotation-invariant (LiteSAM's coarse matching) fails once the
frame is turned more than ~30 deg against the map crop, which is what a wrong heading does: the
crop is cut along the prior's heading. `RotationSearch` wraps any matcher: image 0 is turned
by each of `hypotheses` angles 360/n apart, each turn is scored with the wrapped matcher's cheap
`search_match` pass (LiteSAM: its coarse level only, ~1/3 of a forward) by the inliers of a
similarity fit, and the best turn alone is matched in full. Points come back in image 0's own
pixels, so the localizer's geometry (homography, PnP) is untouched: the PnP attitude then says
how far off the prior heading was.

A wrong height (baro error, terrain above the map's, a focal length off) zooms the frame
against the crop the same way, and LiteSAM's coarse level tolerates ~1.25x of it. With `zooms`
> 1 every turn is also tried at zoom factors `zoom_step`^k about 1 (image 0 shrunk for a zoom
below 1, image 1 for one above, so no search pass costs more than the plain one); the best
(turn, zoom) is matched in full (a zoom above 1 then enlarges image 0 instead, so image 1's
points keep their precision: that match costs zoom^2 a plain one) and its points brought back
alike.

Cost: `hypotheses` x `zooms` search passes plus one full match (the search pass of the
relocalizer pays as many per window). With n turns the residual rotation left to the matcher is
at most 180/n deg; with zoom step r the residual scale at most sqrt(r) within the zooms' span.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from orthonav.matcher.base import Matcher, Matches, check_image, fit_similarity, resample
from orthonav.nav.camera import to_cv_index
from orthonav.nav.errors import ConfigError

MIN_FIT_POINTS = 3  # a similarity needs two points; three make its inlier count mean something
MAX_ROTATION_HYPOTHESES = 72  # 5 deg apart: finer than any matcher needs
MAX_SCALE_HYPOTHESES = 7  # step^-3 .. step^3: 0.24-4.1x at the default step
DEFAULT_ZOOM_STEP = 1.6  # residual <= 1.26x: what LiteSAM's coarse level still matches


def hypothesis_angles(n: int) -> list[float]:
    """n turns 360/n apart in (-180, 180], ordered by size (0 first: it wins ties)."""
    angles = [((k * 360.0 / n + 180.0) % 360.0) - 180.0 for k in range(n)]
    return sorted((180.0 if a == -180.0 else a for a in angles), key=lambda a: (abs(a), a))


def zoom_factors(n: int, step: float) -> list[float]:
    """n zoom factors step^k about 1 (n odd), ordered by size of the zoom (1 first: it wins ties)."""
    half = n // 2
    return sorted((step**k for k in range(-half, half + 1)), key=lambda z: (abs(math.log(z)), z))


def check_scale_hypotheses(n, step) -> tuple[int, float]:
    """`localizer.scale_hypotheses` and `localizer.scale_step` validated: (n, step)."""
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or not (1 <= n <= MAX_SCALE_HYPOTHESES and n % 2 == 1):
        raise ConfigError(f"localizer.scale_hypotheses: expected an odd integer in [1, {MAX_SCALE_HYPOTHESES}] (1 = off), got {n!r}")
    if isinstance(step, bool) or not isinstance(step, (int, float, np.floating)) or not 1.05 <= float(step) <= 4.0:
        raise ConfigError(f"localizer.scale_step: expected a zoom ratio in [1.05, 4], got {step!r}")
    return int(n), float(step)


def turn_image(img: np.ndarray, angle_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """`img` turned clockwise (as displayed) by `angle_deg` about its centre on a canvas that
    holds all of it, and the 3x3 map from `img`'s continuous pixels to the turned image's."""
    h, w = img.shape[:2]
    k = angle_deg / 90.0
    if abs(k - round(k)) < 1e-9:  # quarter turns: exact, no resampling
        q = int(round(k)) % 4
        turned = np.ascontiguousarray(np.rot90(img, k=-q))
        a = math.radians(90.0 * q)
    else:
        a = math.radians(angle_deg)
        turned = None
    c, s = math.cos(a), math.sin(a)
    c, s = round(c) if abs(c - round(c)) < 1e-12 else c, round(s) if abs(s - round(s)) < 1e-12 else s
    corners = np.array([[0.0, 0.0], [w, 0.0], [w, h], [0.0, h]])
    rot = np.array([[c, -s], [s, c]])
    turned_corners = corners @ rot.T
    lo = turned_corners.min(axis=0)
    size = np.ceil(turned_corners.max(axis=0) - lo - 1e-9).astype(int)
    transform = np.array([[c, -s, -lo[0]], [s, c, -lo[1]], [0.0, 0.0, 1.0]])
    if turned is None:
        turned = cv2.warpAffine(img, to_cv_index(transform)[:2], (int(size[0]), int(size[1])), flags=cv2.INTER_LINEAR,
                                borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return turned, transform


def zoomed_pair(img0: np.ndarray, img1: np.ndarray, angle_deg: float, zoom: float, enlarge: bool = False):
    """The pair a (turn, zoom) hypothesis matches: img0 turned by `angle_deg`, then img0 shrunk by
    `zoom` (< 1) or, for a zoom > 1, img1 shrunk by 1/`zoom` (cheap: for scoring) or with
    `enlarge` img0 enlarged by `zoom` (image 1's points keep their precision: for the full
    match). Returns (image 0, the 3x3 map from img0's pixels to it, image 1, the per-axis
    factors from image 1's pixels back to img1's)."""
    a, transform = turn_image(img0, angle_deg)
    b = img1
    if zoom < 1.0 or (zoom > 1.0 and enlarge):
        if zoom < 1.0:
            scaled = resample(a, zoom)
        else:
            scaled = cv2.resize(a, (round(a.shape[1] * zoom), round(a.shape[0] * zoom)), interpolation=cv2.INTER_LINEAR)
        transform = np.diag([scaled.shape[1] / a.shape[1], scaled.shape[0] / a.shape[0], 1.0]) @ transform
        a = scaled
    elif zoom > 1.0:
        b = resample(img1, 1.0 / zoom)
    return a, transform, b, np.array([img1.shape[1] / b.shape[1], img1.shape[0] / b.shape[0]])


def similarity_inliers(m: Matches, threshold_px: float) -> int:
    """Inliers of a RANSAC similarity (4 DOF) between the two point sets: how well a turn matched."""
    if len(m) < MIN_FIT_POINTS:
        return 0
    _, mask = fit_similarity(m.kpts0, m.kpts1, threshold_px, max_iters=2000, confidence=0.999, refine_iters=0)
    return int(mask.sum())


def points_back(m: Matches, transform: np.ndarray, shape0: tuple[int, int], scale1=(1.0, 1.0)) -> Matches:
    """Matches of a turned (zoomed) image 0 in the original image 0's pixels, image 1's points
    scaled by `scale1` (points that fell on the turned canvas's padding are dropped)."""
    if len(m) == 0:
        return m
    k0, keep = _in_image0(m, transform, shape0)
    return Matches(k0[keep], m.kpts1[keep] * np.asarray(scale1, float), m.conf[keep])


def inside(m: Matches, transform: np.ndarray, shape0: tuple[int, int]) -> np.ndarray:
    """Which of `m`'s image-0 points map back inside the original image 0 (not the padding)."""
    return _in_image0(m, transform, shape0)[1]


def _in_image0(m: Matches, transform: np.ndarray, shape0: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """`m`'s image-0 points in the original image 0's pixels, and which of them lie inside it."""
    inv = np.linalg.inv(transform)
    k0 = m.kpts0 @ inv[:2, :2].T + inv[:2, 2]
    h, w = shape0
    return k0, (k0[:, 0] >= 0) & (k0[:, 0] <= w) & (k0[:, 1] >= 0) & (k0[:, 1] <= h)


class RotationSearch(Matcher):
    """`inner` made to cope with a heading error of any size, and with `zooms` > 1 a scale error
    (see the module docstring). Its `name` is the inner matcher's: the fixes it makes are that
    matcher's fixes (the covariance calibration applies)."""

    def __init__(self, inner: Matcher, hypotheses: int = 8, score_px: int = 320, zooms: int = 1,
                 zoom_step: float = DEFAULT_ZOOM_STEP) -> None:
        if not isinstance(inner, Matcher):
            raise ConfigError(f"rotation search: expected a Matcher to wrap, got {type(inner).__name__}")
        zooms, zoom_step = check_scale_hypotheses(zooms, zoom_step)
        lo = 1 if zooms > 1 else 2
        if isinstance(hypotheses, bool) or not isinstance(hypotheses, int) or not lo <= hypotheses <= MAX_ROTATION_HYPOTHESES:
            raise ConfigError(f"localizer.rotation_hypotheses: expected 1 (off) or an integer in [2, {MAX_ROTATION_HYPOTHESES}], "
                              f"got {hypotheses!r}" + ("" if zooms > 1 else " (with scale_hypotheses 1 there is nothing to search)"))
        if isinstance(score_px, bool) or not isinstance(score_px, int) or score_px < 64:
            raise ConfigError(f"rotation search: score_px must be an integer >= 64, got {score_px!r}")
        self.inner = inner
        self.hypotheses = hypotheses
        self.score_px = score_px
        self.angles = hypothesis_angles(hypotheses) if hypotheses > 1 else [0.0]
        self.zooms = zoom_factors(zooms, zoom_step)
        self.name = inner.name
        self.rotation_invariant = hypotheses > 1 or bool(getattr(inner, "rotation_invariant", False))
        self.search_point_error_px = inner.search_point_error_px
        self.search_frame_px = inner.search_frame_px
        # A search-pass point sits up to search_point_error_px from where the full match puts it.
        self.fit_threshold_px = max(3.0, 1.5 * inner.search_point_error_px)

    @property
    def turns(self) -> bool:
        """Whether headings are searched (not only zooms)."""
        return self.hypotheses > 1

    def largest_zoom_out(self) -> float:
        """How much more ground than expected a frame the search still matches may show."""
        return 1.0 / min(self.zooms)

    def best_hypothesis(self, img0: np.ndarray, img1: np.ndarray, shrink: bool = True
                        ) -> tuple[tuple[float, float], Matches, list[int]]:
        """((angle, zoom) of the best hypothesis, its search matches in img0/img1 pixels, the score
        of every hypothesis, angles outer, zooms inner). With `shrink` the hypotheses are scored on
        copies at most `score_px` on their longest side: only which one matches best is wanted
        then, and the search pass of a large crop costs its pixels (the matches returned are then
        the small copies' in full-size pixels, coarser). Each is scored by the inliers of a
        similarity fit in the pixels it was matched in."""
        a, b = img0, img1
        if shrink and max(*img0.shape, *img1.shape) > self.score_px:
            f = self.score_px / max(*img0.shape, *img1.shape)
            a, b = resample(img0, f), resample(img1, f)
        sx0, sy0 = img0.shape[1] / a.shape[1], img0.shape[0] / a.shape[0]  # exact per-axis ratios back
        sx1, sy1 = img1.shape[1] / b.shape[1], img1.shape[0] / b.shape[0]
        best: tuple[int, tuple[float, float], Matches] | None = None
        scores = []
        for angle in self.angles:
            for zoom in self.zooms:
                a2, transform, b2, scale1 = zoomed_pair(a, b, angle, zoom)
                raw = self.inner.search_match(a2, b2)
                keep = inside(raw, transform, a.shape)
                score = similarity_inliers(Matches(raw.kpts0[keep], raw.kpts1[keep], raw.conf[keep]), self.fit_threshold_px)
                scores.append(score)
                if best is None or score > best[0]:
                    best = (score, (angle, zoom), points_back(raw, transform, a.shape, scale1))
        _, hypothesis, m = best
        if (a is not img0) and len(m):
            m = Matches(m.kpts0 * [sx0, sy0], m.kpts1 * [sx1, sy1], m.conf)
        return hypothesis, m, scores

    def _match(self, img0: np.ndarray, img1: np.ndarray) -> Matches:
        (angle, zoom), _, _ = self.best_hypothesis(img0, img1)
        a, transform, b, scale1 = zoomed_pair(img0, img1, angle, zoom, enlarge=True)
        return points_back(self.inner.match(a, b), transform, img0.shape, scale1)

    def search_match(self, img0: np.ndarray, img1: np.ndarray) -> Matches:
        """The best hypothesis's search matches (no full match): what the relocalizer scores
        windows by. Not shrunk: the relocalizer has sized its frame and windows for the search
        pass already, and its point-error allowance (`search_point_error_px`) is the inner
        matcher's."""
        img0 = check_image(img0, f"{self.name}.search_match img0")
        img1 = check_image(img1, f"{self.name}.search_match img1")
        return self.best_hypothesis(img0, img1, shrink=False)[1]
