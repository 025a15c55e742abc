"""TUM trajectory files (`timestamp tx ty tz qx qy qz qw`), which evo and most SLAM tools read.

Positions are written in our local NED frame (m) and the quaternion is body(FRD)->NED, only
reordered to TUM's (x, y, z, w); the header comment says so, evo skips '#' lines.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from orthonav.nav.errors import LogError, MetricsError
from orthonav.nav.messages import NavEstimate
from orthonav.nav.rotation import quat_normalize

HEADER = "# timestamp tx ty tz qx qy qz qw  (local NED metres; quaternion body FRD -> NED)"


@dataclass(frozen=True)
class TumTrajectory:
    t: np.ndarray  # (N,)
    position: np.ndarray  # (N, 3)
    attitude: np.ndarray  # (N, 4) w, x, y, z


def write_tum(path: str | Path, t, position, attitude) -> Path:
    """Write a trajectory; `attitude` as (w, x, y, z) quaternions."""
    t = np.asarray(t, float)
    p = np.asarray(position, float)
    q = np.asarray(attitude, float)
    n = t.shape[0] if t.ndim == 1 else -1
    if t.ndim != 1 or p.shape != (n, 3) or q.shape != (n, 4):
        raise MetricsError(f"write_tum: expected t (N,), position (N, 3), attitude (N, 4); got {t.shape}, {p.shape}, "
                           f"{q.shape}")
    if not (np.all(np.isfinite(t)) and np.all(np.isfinite(p)) and np.all(np.isfinite(q))):
        raise MetricsError("write_tum: non-finite value in t, position or attitude")
    if n > 1 and np.any(np.diff(t) <= 0):
        raise MetricsError("write_tum: timestamps must increase strictly")
    norms = np.linalg.norm(q, axis=1)
    if np.any(np.abs(norms - 1.0) > 1e-3):
        raise MetricsError(f"write_tum: attitude must be unit quaternions (norm off by up to {np.max(np.abs(norms - 1)):.3g})")
    q = quat_normalize(q)
    rows = np.column_stack([t, p, q[:, 1:], q[:, :1]])
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savetxt(path, rows, fmt=["%.6f"] + ["%.6f"] * 3 + ["%.9f"] * 4, header=HEADER[2:], comments="# ")
    return path


def write_estimates(path: str | Path, estimates: list[NavEstimate]) -> Path:
    if not estimates:
        raise MetricsError("write_estimates: no estimates to write")
    return write_tum(path, [e.t for e in estimates], [e.position_ned for e in estimates], [e.attitude for e in estimates])


def read_tum(path: str | Path) -> TumTrajectory:
    path = Path(path)
    if not path.is_file():
        raise LogError(f"{path}: no such TUM trajectory file")
    try:
        rows = np.loadtxt(path, comments="#", ndmin=2)
    except ValueError as exc:
        raise LogError(f"{path}: not a TUM trajectory ({exc})") from None
    if rows.size == 0 or rows.shape[1] != 8:
        raise LogError(f"{path}: expected 8 columns (timestamp tx ty tz qx qy qz qw), got shape {rows.shape}")
    return TumTrajectory(rows[:, 0], rows[:, 1:4], np.column_stack([rows[:, 7], rows[:, 4:7]]))
