"""Attitude helpers. Quaternions are Hamilton, (w, x, y, z), rotating body FRD -> NED.

Euler angles are roll, pitch, yaw (ZYX) in radians and exist for display and for building
attitudes from human-friendly numbers; all computation goes through quaternions or DCMs.
Functions accept a single quaternion (4,) or a stack (N, 4).
"""

from __future__ import annotations

import math

import numpy as np


def quat_normalize(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    q = q / n
    # Canonical sign (w >= 0) so equal rotations compare equal.
    return np.where(q[..., :1] < 0, -q, q)


def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a ⊗ b (apply b first, then a)."""
    a = np.asarray(a, dtype=np.float64)
    b = np.asarray(b, dtype=np.float64)
    w1, x1, y1, z1 = np.moveaxis(a, -1, 0)
    w2, x2, y2, z2 = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
            w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
            w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
            w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        ],
        axis=-1,
    )


def quat_conjugate(q: np.ndarray) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    return q * np.array([1.0, -1.0, -1.0, -1.0])


def quat_from_euler(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """Body->NED quaternion from ZYX Euler angles (rad)."""
    cr, sr = np.cos(np.asarray(roll) / 2), np.sin(np.asarray(roll) / 2)
    cp, sp = np.cos(np.asarray(pitch) / 2), np.sin(np.asarray(pitch) / 2)
    cy, sy = np.cos(np.asarray(yaw) / 2), np.sin(np.asarray(yaw) / 2)
    q = np.stack(
        [
            cr * cp * cy + sr * sp * sy,
            sr * cp * cy - cr * sp * sy,
            cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy,
        ],
        axis=-1,
    )
    return quat_normalize(q)


def dcm_from_euler(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """DCM C_nb (body->NED) from scalar ZYX Euler angles (rad), in scalar math for per-step use;
    equal to quat_to_dcm(quat_from_euler(roll, pitch, yaw))."""
    cr, sr = math.cos(roll), math.sin(roll)
    cp, sp = math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    return np.array(
        [
            [cp * cy, sr * sp * cy - cr * sy, cr * sp * cy + sr * sy],
            [cp * sy, sr * sp * sy + cr * cy, cr * sp * sy - sr * cy],
            [-sp, sr * cp, cr * cp],
        ]
    )


def quat_from_euler_floats(roll: float, pitch: float, yaw: float) -> tuple[float, float, float, float]:
    """`quat_from_euler` for scalar angles, in float math and without the sign canonicalisation
    (w may come out negative; `quat_normalize_floats` fixes it); for per-step use."""
    cr, sr = math.cos(roll * 0.5), math.sin(roll * 0.5)
    cp, sp = math.cos(pitch * 0.5), math.sin(pitch * 0.5)
    cy, sy = math.cos(yaw * 0.5), math.sin(yaw * 0.5)
    return (
        cr * cp * cy + sr * sp * sy,
        sr * cp * cy - cr * sp * sy,
        cr * sp * cy + sr * cp * sy,
        cr * cp * sy - sr * sp * cy,
    )


def quat_multiply_floats(a, b) -> tuple[float, float, float, float]:
    """`quat_multiply` of two single quaternions given as 4 floats each, in float math (numpy's
    per-call overhead on 4-vectors is most of the cost of a per-step product)."""
    w1, x1, y1, z1 = a
    w2, x2, y2, z2 = b
    return (
        w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
        w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
        w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
    )


def quat_normalize_floats(q) -> np.ndarray:
    """`quat_normalize` of one quaternion given as 4 floats: unit length, w >= 0, as an array."""
    w, x, y, z = q
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if w < 0:
        n = -n
    return np.array((w / n, x / n, y / n, z / n))


def euler_from_quat(q: np.ndarray) -> np.ndarray:
    """(roll, pitch, yaw) in rad from a body->NED quaternion; yaw in (-pi, pi]."""
    q = np.asarray(q, dtype=np.float64)
    if q.shape == (4,):  # scalar math for the per-step single-attitude case
        return np.array(euler_from_quat_floats(*q.tolist()))
    w, x, y, z = np.moveaxis(q, -1, 0)
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return np.stack([roll, pitch, yaw], axis=-1)


def euler_from_quat_floats(w: float, x: float, y: float, z: float) -> tuple[float, float, float]:
    """`euler_from_quat` of one unit quaternion given as 4 floats, as 3 floats (per-step use)."""
    return (
        math.atan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y)),
        math.asin(min(max(2 * (w * y - z * x), -1.0), 1.0)),
        math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z)),
    )


def quat_to_dcm(q: np.ndarray) -> np.ndarray:
    """DCM C_nb (3x3, or Nx3x3) with v_ned = C_nb @ v_body."""
    w, x, y, z = np.moveaxis(quat_normalize(q), -1, 0)
    return np.stack(
        [
            np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)], axis=-1),
            np.stack([2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)], axis=-1),
            np.stack([2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)], axis=-1),
        ],
        axis=-2,
    )


def dcm_to_quat(c: np.ndarray) -> np.ndarray:
    """Quaternion (w, x, y, z) from a single body->NED DCM (Shepperd's method, stable).

    Scalar float arithmetic: this runs once per simulator step, where numpy's per-call
    overhead on 3x3 inputs dominated."""
    (c00, c01, c02), (c10, c11, c12), (c20, c21, c22) = np.asarray(c, dtype=np.float64).tolist()
    tr = c00 + c11 + c22
    if tr > 0:
        s = math.sqrt(tr + 1.0) * 2
        q = (0.25 * s, (c21 - c12) / s, (c02 - c20) / s, (c10 - c01) / s)
    elif c00 > c11 and c00 > c22:
        s = math.sqrt(1.0 + c00 - c11 - c22) * 2
        q = ((c21 - c12) / s, 0.25 * s, (c01 + c10) / s, (c02 + c20) / s)
    elif c11 > c22:
        s = math.sqrt(1.0 + c11 - c00 - c22) * 2
        q = ((c02 - c20) / s, (c01 + c10) / s, 0.25 * s, (c12 + c21) / s)
    else:
        s = math.sqrt(1.0 + c22 - c00 - c11) * 2
        q = ((c10 - c01) / s, (c02 + c20) / s, (c12 + c21) / s, 0.25 * s)
    return quat_normalize_floats(q)


def quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate body vector(s) into NED."""
    return np.einsum("...ij,...j->...i", quat_to_dcm(q), np.asarray(v, dtype=np.float64))


def rotvec_to_quat(phi: np.ndarray) -> np.ndarray:
    """Quaternion of a rotation vector (axis * angle, rad)."""
    phi = np.asarray(phi, dtype=np.float64)
    angle = np.linalg.norm(phi, axis=-1, keepdims=True)
    half = angle / 2
    # sin(a/2)/a -> 1/2 as a -> 0
    k = np.where(angle > 1e-12, np.sin(half) / np.where(angle > 1e-12, angle, 1.0), 0.5 - angle**2 / 48)
    return np.concatenate([np.cos(half), phi * k], axis=-1)


def quat_to_rotvec(q: np.ndarray) -> np.ndarray:
    q = quat_normalize(q)
    w = np.clip(q[..., :1], -1.0, 1.0)
    v = q[..., 1:]
    s = np.linalg.norm(v, axis=-1, keepdims=True)
    angle = 2 * np.arctan2(s, w)
    k = np.where(s > 1e-12, angle / np.where(s > 1e-12, s, 1.0), 2.0)
    return v * k


def wrap_angle(a: np.ndarray | float) -> np.ndarray | float:
    """Wrap to (-pi, pi]."""
    return -((-np.asarray(a) + np.pi) % (2 * np.pi) - np.pi)
