"""Matching under an unknown heading error: try turns of image 0, keep the one that matches.

A matcher whose features are not rotation-invariant (LiteSAM's coarse matching) fails once the
frame is turned more than ~30 deg against the map crop, which is what a wrong heading does: the
crop is cut along the prior's heading. `RotationSearch` wraps any matcher: image 0 is turned
by each of `hypotheses` angles 360/n apart, each turn is scored with the wrapped matcher's cheap
`search_match` pass (LiteSAM: its coarse level only, ~1/3 of a forward) by the inliers of a
similarity fit, and the best turn alone is matched in full. Points come back in image 0's own
pixels, so the localizer's geometry (homography, PnP) is untouched: the PnP attitude then says
how far off the prior heading was.

Cost: `hypotheses` search passes plus one full match (the search pass of the relocalizer pays
`hypotheses` passes per window). With n turns the residual rotation left to the matcher is at
most 180/n deg.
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


def hypothesis_angles(n: int) -> list[float]:
    """n turns 360/n apart in (-180, 180], ordered by size (0 first: it wins ties)."""
    angles = [((k * 360.0 / n + 180.0) % 360.0) - 180.0 for k in range(n)]
    return sorted((180.0 if a == -180.0 else a for a in angles), key=lambda a: (abs(a), a))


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


def similarity_inliers(m: Matches, threshold_px: float) -> int:
    """Inliers of a RANSAC similarity (4 DOF) between the two point sets: how well a turn matched."""
    if len(m) < MIN_FIT_POINTS:
        return 0
    _, mask = fit_similarity(m.kpts0, m.kpts1, threshold_px, max_iters=2000, confidence=0.999, refine_iters=0)
    return int(mask.sum())


def points_back(m: Matches, transform: np.ndarray, shape0: tuple[int, int]) -> Matches:
    """Matches of a turned image 0 in the original image 0's pixels (points that fell on the
    turned canvas's padding are dropped)."""
    if len(m) == 0:
        return m
    inv = np.linalg.inv(transform)
    k0 = m.kpts0 @ inv[:2, :2].T + inv[:2, 2]
    h, w = shape0
    keep = (k0[:, 0] >= 0) & (k0[:, 0] <= w) & (k0[:, 1] >= 0) & (k0[:, 1] <= h)
    return Matches(k0[keep], m.kpts1[keep], m.conf[keep])


class RotationSearch(Matcher):
    """`inner` made to cope with a heading error of any size (see the module docstring). Its
    `name` is the inner matcher's: the fixes it makes are that matcher's fixes (the covariance
    calibration applies)."""

    def __init__(self, inner: Matcher, hypotheses: int = 8, score_px: int = 320) -> None:
        if not isinstance(inner, Matcher):
            raise ConfigError(f"rotation search: expected a Matcher to wrap, got {type(inner).__name__}")
        if isinstance(hypotheses, bool) or not isinstance(hypotheses, int) or not 2 <= hypotheses <= MAX_ROTATION_HYPOTHESES:
            raise ConfigError(f"localizer.rotation_hypotheses: expected 1 (off) or an integer in [2, {MAX_ROTATION_HYPOTHESES}], "
                              f"got {hypotheses!r}")
        if isinstance(score_px, bool) or not isinstance(score_px, int) or score_px < 64:
            raise ConfigError(f"rotation search: score_px must be an integer >= 64, got {score_px!r}")
        self.inner = inner
        self.hypotheses = hypotheses
        self.score_px = score_px
        self.angles = hypothesis_angles(hypotheses)
        self.name = inner.name
        self.rotation_invariant = True
        self.search_point_error_px = inner.search_point_error_px
        self.search_frame_px = inner.search_frame_px
        # A search-pass point sits up to search_point_error_px from where the full match puts it.
        self.fit_threshold_px = max(3.0, 1.5 * inner.search_point_error_px)

    def best_turn(self, img0: np.ndarray, img1: np.ndarray, shrink: bool = True) -> tuple[float, Matches, list[int]]:
        """(best angle, its search matches in img0/img1 pixels, the score of every angle). With
        `shrink` the turns are scored on copies at most `score_px` on their longest side: only
        which turn matches best is wanted then, and the search pass of a large crop costs its
        pixels (the matches returned are then the small copies' in full-size pixels, coarser)."""
        a, b = img0, img1
        if shrink and max(*img0.shape, *img1.shape) > self.score_px:
            f = self.score_px / max(*img0.shape, *img1.shape)
            a, b = resample(img0, f), resample(img1, f)
        sx0, sy0 = img0.shape[1] / a.shape[1], img0.shape[0] / a.shape[0]  # exact per-axis ratios back
        sx1, sy1 = img1.shape[1] / b.shape[1], img1.shape[0] / b.shape[0]
        best: tuple[int, float, Matches] | None = None
        scores = []
        for angle in self.angles:
            turned, transform = turn_image(a, angle)
            m = points_back(self.inner.search_match(turned, b), transform, a.shape)
            score = similarity_inliers(m, self.fit_threshold_px)
            scores.append(score)
            if best is None or score > best[0]:
                best = (score, angle, m)
        _, angle, m = best
        if (a is not img0) and len(m):
            m = Matches(m.kpts0 * [sx0, sy0], m.kpts1 * [sx1, sy1], m.conf)
        return angle, m, scores

    def _match(self, img0: np.ndarray, img1: np.ndarray) -> Matches:
        angle, _, _ = self.best_turn(img0, img1)
        turned, transform = turn_image(img0, angle)
        return points_back(self.inner.match(turned, img1), transform, img0.shape)

    def search_match(self, img0: np.ndarray, img1: np.ndarray) -> Matches:
        """The best turn's search matches (no full match): what the relocalizer scores windows by.
        Not shrunk: the relocalizer has sized its frame and windows for the search pass already,
        and its point-error allowance (`search_point_error_px`) is the inner matcher's."""
        img0 = check_image(img0, f"{self.name}.search_match img0")
        img1 = check_image(img1, f"{self.name}.search_match img1")
        return self.best_turn(img0, img1, shrink=False)[1]
