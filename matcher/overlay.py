"""Match overlays: the frame beside the map crop it was matched against, inliers in green and
outliers in red — what a user opens in Foxglove to see *why* a fix was accepted or rejected."""

from __future__ import annotations

import cv2
import numpy as np

from orthonav.nav.errors import MatcherError

MAX_LINES = 150  # a readable picture; the counts are in the fix's quality fields


def draw_matches(frame: np.ndarray, crop: np.ndarray, pts_frame: np.ndarray, pts_crop: np.ndarray,
                 inliers: np.ndarray, *, height: int = 360) -> np.ndarray:
    """RGB uint8 image: `frame` (left) and `crop` (right) scaled to `height` px, with lines
    between matched points (continuous pixel coordinates of each image)."""
    pts_frame = np.asarray(pts_frame, float).reshape(-1, 2)
    pts_crop = np.asarray(pts_crop, float).reshape(-1, 2)
    inliers = np.asarray(inliers, bool).ravel()
    if not (len(pts_frame) == len(pts_crop) == len(inliers)):
        raise MatcherError(f"draw_matches: {len(pts_frame)} frame points, {len(pts_crop)} crop points and "
                           f"{len(inliers)} inlier flags must have the same length")
    sides, scales = [], []
    for img in (frame, crop):
        img = np.asarray(img)
        if img.dtype != np.uint8 or img.ndim not in (2, 3):
            raise MatcherError(f"draw_matches: expected uint8 gray or RGB images, got {img.dtype} {img.shape}")
        rgb = cv2.cvtColor(img, cv2.COLOR_GRAY2RGB) if img.ndim == 2 else img
        s = height / rgb.shape[0]
        sides.append(cv2.resize(rgb, (max(1, round(rgb.shape[1] * s)), height), interpolation=cv2.INTER_AREA))
        scales.append(s)
    canvas = np.ascontiguousarray(np.hstack(sides))
    offset = sides[0].shape[1]
    keep = np.linspace(0, len(inliers) - 1, min(MAX_LINES, len(inliers))).astype(int) if len(inliers) else []
    for k in keep:
        a = tuple(int(v) for v in np.round(pts_frame[k] * scales[0] - 0.5))
        b = tuple(int(v) for v in np.round(pts_crop[k] * scales[1] - 0.5 + [offset, 0]))
        color = (40, 220, 60) if inliers[k] else (230, 40, 40)
        cv2.line(canvas, a, b, color, 1, cv2.LINE_AA)
    label = f"{int(inliers.sum())}/{len(inliers)} inliers"
    cv2.putText(canvas, label, (8, 22), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 0), 2, cv2.LINE_AA)
    return canvas
