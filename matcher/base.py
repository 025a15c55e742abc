"""The one interface every matcher implements, and the `Matches` it returns.

A matcher takes two grayscale images (a camera frame and a map crop, or any two images) and
returns corresponding points. Points are continuous pixel coordinates with the origin at the
top-left corner of the top-left pixel, as everywhere in orthonav: OpenCV keypoints put pixel
centres at integers, so OpenCV-based matchers add 0.5 (`from_cv_points`).
"""

from __future__ import annotations

import abc
from dataclasses import dataclass

import cv2
import numpy as np

from orthonav.nav.errors import MatcherError

MIN_IMAGE_SIDE = 16  # smaller images carry no usable features and break pyramid-based detectors


def _points(value, name: str) -> np.ndarray:
    arr = np.array(value, dtype=np.float64)  # a copy, so freezing it never touches the caller's array
    if arr.size == 0:
        arr = arr.reshape(0, 2)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise MatcherError(f"Matches.{name}: expected an (N, 2) array of (x, y) pixels, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise MatcherError(f"Matches.{name}: keypoints must be finite")
    return arr


@dataclass(frozen=True)
class Matches:
    """N correspondences: `kpts0[i]` in image 0 matches `kpts1[i]` in image 1 with confidence
    `conf[i]` in [0, 1] (higher is better; each matcher documents what it means)."""

    kpts0: np.ndarray
    kpts1: np.ndarray
    conf: np.ndarray

    def __post_init__(self) -> None:
        k0 = _points(self.kpts0, "kpts0")
        k1 = _points(self.kpts1, "kpts1")
        c = np.array(self.conf, dtype=np.float64).reshape(-1)
        if k1.shape != k0.shape:
            raise MatcherError(f"Matches.kpts1: expected shape {k0.shape} like kpts0, got {k1.shape}")
        if c.shape != (len(k0),):
            raise MatcherError(f"Matches.conf: expected shape ({len(k0)},), got {c.shape}")
        if not np.all(np.isfinite(c)):
            raise MatcherError("Matches.conf: confidences must be finite")
        for name, arr in (("kpts0", k0), ("kpts1", k1), ("conf", c)):
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)

    def __len__(self) -> int:
        return len(self.kpts0)

    @classmethod
    def empty(cls) -> Matches:
        return cls(np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0))

    @classmethod
    def from_cv_points(cls, pts0, pts1, conf) -> Matches:
        """Build from OpenCV-convention points (pixel centres at integers)."""
        return cls(np.asarray(pts0, np.float64).reshape(-1, 2) + 0.5, np.asarray(pts1, np.float64).reshape(-1, 2) + 0.5, conf)

    def top(self, k: int) -> Matches:
        """The `k` most confident matches (all if fewer)."""
        if len(self) <= k:
            return self
        idx = np.argsort(-self.conf, kind="stable")[:k]
        return Matches(self.kpts0[idx], self.kpts1[idx], self.conf[idx])


def resample(gray: np.ndarray, scale: float) -> np.ndarray:
    """Downsample by `scale` (continuous pixel coordinates scale by it, to within the rounding of
    the size: the exact ratio is the shapes')."""
    if scale >= 0.999:
        return gray
    h, w = gray.shape
    return cv2.resize(gray, (max(16, round(w * scale)), max(16, round(h * scale))), interpolation=cv2.INTER_AREA)


def fit_similarity(pts0: np.ndarray, pts1: np.ndarray, threshold_px: float, max_iters: int = 10000,
                   confidence: float = 0.9999, refine_iters: int = 10) -> tuple[np.ndarray | None, np.ndarray]:
    """Rotation + uniform scale + translation pts0 -> pts1 by RANSAC: the 3x3 and the inlier
    mask; (None, no inliers) without a consensus or with fewer than two points."""
    none = np.zeros(len(pts0), bool)
    if len(pts0) < 2:
        return None, none
    a, mask = cv2.estimateAffinePartial2D(np.asarray(pts0, np.float64), np.asarray(pts1, np.float64), method=cv2.RANSAC,
                                          ransacReprojThreshold=threshold_px, maxIters=max_iters, confidence=confidence,
                                          refineIters=refine_iters)
    if a is None or mask is None:
        return None, none
    return np.vstack([a, [0.0, 0.0, 1.0]]), mask.ravel().astype(bool)


def check_image(img, name: str) -> np.ndarray:
    """Validate a matcher input: HxW uint8 grayscale of at least MIN_IMAGE_SIDE pixels a side."""
    if not isinstance(img, np.ndarray):
        raise MatcherError(f"{name}: expected a numpy array, got {type(img).__name__}")
    if img.dtype != np.uint8:
        raise MatcherError(f"{name}: expected dtype uint8, got {img.dtype}")
    if img.ndim != 2:
        raise MatcherError(f"{name}: expected an HxW grayscale image, got shape {img.shape} (convert RGB with CameraFrame.gray)")
    if min(img.shape) < MIN_IMAGE_SIDE:
        raise MatcherError(f"{name}: expected at least {MIN_IMAGE_SIDE}x{MIN_IMAGE_SIDE} pixels, got {img.shape[1]}x{img.shape[0]}")
    return np.ascontiguousarray(img)


class Matcher(abc.ABC):
    """A two-view matcher. Subclasses set `name` and implement `_match` on validated images;
    `match` is the public entry point and checks the inputs once for all of them."""

    name: str = "matcher"
    # How far `search_match` points may sit from where `match` would put them (px): relocalization
    # widens its fit threshold by this and, when it is not 0, fits a similarity instead of a
    # homography (quantized points cannot resolve perspective). 0 when `search_match` is `match`.
    search_point_error_px: float = 0.0
    # Long side (px) of the frame when relocalization scores windows with it (the search GSD):
    # keypoint detectors need the pixels (SIFT on the AVL benchmark's hard band: 80 % hits at 192,
    # 74 % at 128 on Autzen, 100 vs 80 % on Vienna).
    search_frame_px: int = 192
    # Whether matches do not depend on how the two images are turned to each other (oriented
    # keypoints: SIFT, ORB). A fix's heading then owes nothing to the prior's (see
    # matcher.crop_localizer: no heading gate, the fix marked as heading-free for the estimator).
    rotation_invariant: bool = False

    def match(self, img0: np.ndarray, img1: np.ndarray) -> Matches:
        """Correspondences between `img0` and `img1` (HxW uint8 grayscale, any size)."""
        a = check_image(img0, f"{self.name}.match img0")
        b = check_image(img1, f"{self.name}.match img1")
        return self._match(a, b)

    def search_match(self, img0: np.ndarray, img1: np.ndarray) -> Matches:
        """Correspondences good enough to score relocalization windows (which window holds the
        frame, roughly where), not to make a fix. A matcher with a cheaper, coarser pass
        overrides this (LiteSAM: its coarse level only); the default is `match`."""
        return self.match(img0, img1)

    @abc.abstractmethod
    def _match(self, img0: np.ndarray, img1: np.ndarray) -> Matches:
        """Match two validated images."""

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.name}>"
