"""Pinhole camera model shared by the renderer (sim) and the localizer (matcher).

Pixel coordinates are continuous with the origin at the top-left corner of the top-left
pixel (pixel (i, j) has its centre at (i + 0.5, j + 0.5)), as for map pixels; the principal
point is the image centre (W/2, H/2). `to_cv_index` converts a homography into OpenCV's
pixel-index convention (centres at integers) for cv2.warp*.
Camera axes are OpenCV's optical frame (x right, y down, z forward). The default nadir mount
puts image-up toward the nose: x_cam = +y_body, y_cam = -x_body, z_cam = +z_body.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from orthonav.nav.errors import ConfigError
from orthonav.nav.rotation import quat_to_dcm
from orthonav.nav.validate import as_matrix, as_vector, positive

# v_cam = R_CB_NADIR @ v_body
R_CB_NADIR = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class PinholeCamera:
    """Intrinsics from horizontal FOV and resolution, plus the mount in the body frame."""

    width: int = 640
    height: int = 480
    hfov_deg: float = 60.0
    r_cam_body: np.ndarray = field(default_factory=lambda: R_CB_NADIR.copy())  # v_cam = R v_body
    lever_arm_body: np.ndarray = field(default_factory=lambda: np.zeros(3))  # camera centre in body FRD, m

    def __post_init__(self) -> None:
        for name in ("width", "height"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or not 8 <= v <= 16384:
                raise ConfigError(f"camera.{name}: expected an integer number of pixels in [8, 16384], got {v!r}")
        hfov = positive(self.hfov_deg, "camera.hfov_deg", ConfigError)
        if hfov >= 170.0:
            raise ConfigError(f"camera.hfov_deg: a pinhole model needs a FOV below 170 deg, got {hfov}")
        r = as_matrix(self.r_cam_body, (3, 3), "camera.r_cam_body", ConfigError)
        if not np.allclose(r @ r.T, np.eye(3), atol=1e-6) or np.linalg.det(r) < 0:
            raise ConfigError("camera.r_cam_body: expected a rotation matrix (orthonormal, det +1)")
        object.__setattr__(self, "r_cam_body", r)
        object.__setattr__(self, "lever_arm_body", as_vector(self.lever_arm_body, 3, "camera.lever_arm_body", ConfigError))

    @property
    def focal_px(self) -> float:
        return (self.width / 2.0) / math.tan(math.radians(self.hfov_deg) / 2.0)

    @property
    def K(self) -> np.ndarray:
        f = self.focal_px
        return np.array([[f, 0.0, self.width / 2.0], [0.0, f, self.height / 2.0], [0.0, 0.0, 1.0]])

    def gsd_at(self, range_m: float) -> float:
        """Ground sample distance (m/px) at the image centre for a nadir view from `range_m`."""
        return float(range_m) / self.focal_px


@dataclass(frozen=True)
class CameraPose:
    """Camera centre in NED and the rotation R_cn (v_cam = R_cn v_ned)."""

    position_ned: np.ndarray
    r_cam_ned: np.ndarray


def camera_pose(camera: PinholeCamera, position_ned: np.ndarray, attitude: np.ndarray) -> CameraPose:
    """The camera's pose for a vehicle at `position_ned` with body->NED quaternion `attitude`."""
    c_nb = quat_to_dcm(attitude)
    return CameraPose(np.asarray(position_ned, float) + c_nb @ camera.lever_arm_body, camera.r_cam_body @ c_nb.T)


def ground_to_image(camera: PinholeCamera, pose: CameraPose, ground_down: float) -> np.ndarray:
    """Homography mapping ground (north, east, 1) on the plane down = `ground_down` to image
    pixels (continuous convention)."""
    p = pose.position_ned
    a = np.array([[1.0, 0.0, -p[0]], [0.0, 1.0, -p[1]], [0.0, 0.0, ground_down - p[2]]])
    return camera.K @ pose.r_cam_ned @ a


def project(camera: PinholeCamera, pose: CameraPose, points_ned: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (N, 2) of NED points and a mask of those in front of the camera."""
    pts = np.atleast_2d(np.asarray(points_ned, float))
    cam = (pts - pose.position_ned) @ pose.r_cam_ned.T
    z = cam[:, 2]
    uv = (cam @ camera.K.T)[:, :2] / np.where(np.abs(z) > 1e-9, z, np.nan)[:, None]
    return uv, z > 1e-9


def image_to_ground(camera: PinholeCamera, pose: CameraPose, pixels: np.ndarray, ground_down: float) -> np.ndarray:
    """Intersect pixel rays with the plane down = `ground_down`: (N, 2) north/east (NaN where the
    ray misses the plane, i.e. points at or above the horizon)."""
    uv = np.atleast_2d(np.asarray(pixels, float))
    rays_cam = np.c_[uv, np.ones(len(uv))] @ np.linalg.inv(camera.K).T
    rays_ned = rays_cam @ pose.r_cam_ned  # R_nc = R_cn^T, applied row-wise
    dz = ground_down - pose.position_ned[2]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = dz / rays_ned[:, 2]
    s = np.where(s > 0, s, np.nan)
    return pose.position_ned[:2] + rays_ned[:, :2] * s[:, None]


def to_cv_index(h: np.ndarray) -> np.ndarray:
    """Convert a homography between continuous pixel coordinates into OpenCV's index convention."""
    shift = np.array([[1.0, 0.0, 0.5], [0.0, 1.0, 0.5], [0.0, 0.0, 1.0]])
    unshift = np.array([[1.0, 0.0, -0.5], [0.0, 1.0, -0.5], [0.0, 0.0, 1.0]])
    return unshift @ h @ shift
