"""Classical baselines: SIFT and ORB (OpenCV) with Lowe's ratio test.

They are the yardstick a learned matcher has to beat, and they run anywhere OpenCV runs.
Confidence is `1 - d1/d2` (d1, d2: distances to the nearest and second-nearest descriptor in
the other image), so a match that barely passes a ratio test of 0.8 has confidence 0.2 and an
unambiguous one approaches 1.
"""

from __future__ import annotations

import cv2
import numpy as np

from orthonav.matcher.base import Matcher, Matches
from orthonav.nav.errors import MatcherError


def _check_options(name: str, ratio: float, max_keypoints: int) -> tuple[float, int]:
    if isinstance(ratio, bool) or not isinstance(ratio, (int, float)) or not 0.0 < ratio <= 1.0:
        raise MatcherError(f"{name}.ratio: expected a Lowe ratio in (0, 1], got {ratio!r}")
    if isinstance(max_keypoints, bool) or not isinstance(max_keypoints, (int, np.integer)) or max_keypoints < 8:
        raise MatcherError(f"{name}.max_keypoints: expected an integer >= 8, got {max_keypoints!r}")
    return float(ratio), int(max_keypoints)


class _OpenCVMatcher(Matcher):
    """Detect + describe with an OpenCV Feature2D, brute-force 2-NN match, ratio test."""

    def __init__(self, detector, norm: int, ratio: float) -> None:
        self._detector = detector
        self._bf = cv2.BFMatcher(norm)
        self.ratio = ratio

    def _match(self, img0: np.ndarray, img1: np.ndarray) -> Matches:
        kp0, d0 = self._detector.detectAndCompute(img0, None)
        kp1, d1 = self._detector.detectAndCompute(img1, None)
        if d0 is None or d1 is None or len(kp0) < 2 or len(kp1) < 2:
            return Matches.empty()
        pairs = [p for p in self._bf.knnMatch(d0, d1, k=2) if len(p) == 2]
        if not pairs:
            return Matches.empty()
        dist = np.array([(a.distance, b.distance) for a, b in pairs], np.float64)
        idx = np.array([(a.queryIdx, a.trainIdx) for a, _ in pairs], np.int64)
        # d2 == 0 means two identical descriptors: ambiguous, so ratio 1 (rejected).
        ratio = np.where(dist[:, 1] > 0, dist[:, 0] / np.maximum(dist[:, 1], 1e-12), 1.0)
        keep = ratio < self.ratio
        pts0 = np.array([kp.pt for kp in kp0], np.float64)[idx[keep, 0]]
        pts1 = np.array([kp.pt for kp in kp1], np.float64)[idx[keep, 1]]
        return Matches.from_cv_points(pts0, pts1, 1.0 - ratio[keep])


class SiftMatcher(_OpenCVMatcher):
    """OpenCV SIFT, L2 brute force, ratio test. `max_keypoints` caps detections per image."""

    name = "sift"
    rotation_invariant = True

    def __init__(self, ratio: float = 0.8, max_keypoints: int = 4000, contrast_threshold: float = 0.02) -> None:
        ratio, max_keypoints = _check_options(self.name, ratio, max_keypoints)
        if isinstance(contrast_threshold, bool) or not isinstance(contrast_threshold, (int, float)) or contrast_threshold <= 0:
            raise MatcherError(f"sift.contrast_threshold: expected a positive number, got {contrast_threshold!r}")
        # A lower contrast threshold than OpenCV's 0.04 keeps features on low-texture fields.
        super().__init__(cv2.SIFT_create(nfeatures=max_keypoints, contrastThreshold=float(contrast_threshold)), cv2.NORM_L2, ratio)
        self.max_keypoints = max_keypoints


class OrbMatcher(_OpenCVMatcher):
    """OpenCV ORB (oriented FAST + rotated BRIEF), Hamming brute force, ratio test."""

    name = "orb"
    rotation_invariant = True

    def __init__(self, ratio: float = 0.8, max_keypoints: int = 4000, fast_threshold: int = 10) -> None:
        ratio, max_keypoints = _check_options(self.name, ratio, max_keypoints)
        if isinstance(fast_threshold, bool) or not isinstance(fast_threshold, (int, np.integer)) or not 1 <= fast_threshold <= 255:
            raise MatcherError(f"orb.fast_threshold: expected an integer in [1, 255], got {fast_threshold!r}")
        detector = cv2.ORB_create(nfeatures=max_keypoints, fastThreshold=int(fast_threshold))
        super().__init__(detector, cv2.NORM_HAMMING, ratio)
        self.max_keypoints = max_keypoints
