"""Trajectories as TUM text files, the format evo, rpg_trajectory_evaluation and most SLAM tools read.

One pose per line, ``timestamp tx ty tz qx qy qz qw``: seconds since the scenario start, position
in the scenario's local NED frame (x north, y east, z down, metres), attitude the body(FRD)->NED
quaternion written in TUM's (x, y, z, w) order. Values are written with 17 significant digits, so a
float64 reads back bit for bit and a tool's RMSE over these files is ours (evo_ape with
``--project_to_plane xy`` gives metrics.json's ``rmse_h_m`` when fed the scored epochs).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from orthonav.nav.errors import LogError

HEADER = "# timestamp tx ty tz qx qy qz qw  (s since scenario start; local NED m; body FRD->NED quaternion)\n"


@dataclass
class TumTrajectory:
    """Poses at times `t` (n), positions (n, 3) NED m, attitudes (n, 4) body->NED (w, x, y, z)."""

    t: np.ndarray
    position: np.ndarray
    attitude: np.ndarray

    def __post_init__(self) -> None:
        self.t = np.asarray(self.t, np.float64).reshape(-1)
        self.position = np.asarray(self.position, np.float64).reshape(-1, 3)
        self.attitude = np.asarray(self.attitude, np.float64).reshape(-1, 4)
        n = len(self.t)
        if len(self.position) != n or len(self.attitude) != n:
            raise ValueError(f"TUM trajectory: {n} times, {len(self.position)} positions, {len(self.attitude)} attitudes")

    def finite(self) -> TumTrajectory:
        """The poses with a finite time, position and attitude (an estimate before it is initialised is NaN)."""
        ok = np.isfinite(self.t) & np.isfinite(self.position).all(1) & np.isfinite(self.attitude).all(1)
        return TumTrajectory(self.t[ok], self.position[ok], self.attitude[ok])


def write_tum(path: str | Path, traj: TumTrajectory) -> Path:
    """Write `traj` (non-finite poses raise: select them out first); the file is replaced whole."""
    path = Path(path)
    if not (np.isfinite(traj.t).all() and np.isfinite(traj.position).all() and np.isfinite(traj.attitude).all()):
        raise ValueError(f"{path}: a TUM file cannot hold non-finite poses (use TumTrajectory.finite())")
    q = traj.attitude[:, [1, 2, 3, 0]]  # (w, x, y, z) -> TUM's (x, y, z, w)
    rows = np.hstack([traj.t[:, None], traj.position, q])
    tmp = path.with_name(f".{path.name}.partial")
    with tmp.open("w") as f:
        f.write(HEADER)
        for row in rows:
            f.write(" ".join(repr(float(v)) for v in row) + "\n")
    tmp.replace(path)
    return path


def read_tum(path: str | Path) -> TumTrajectory:
    """Read a TUM file (comments and blank lines skipped); a malformed line raises LogError naming it."""
    path = Path(path)
    try:
        lines = path.read_text().splitlines()
    except (OSError, UnicodeDecodeError) as exc:
        raise LogError(f"{path}: cannot read a TUM trajectory: {exc}") from None
    rows = []
    for i, line in enumerate(lines, 1):
        text = line.strip()
        if not text or text.startswith("#"):
            continue
        parts = text.split()
        try:
            values = [float(v) for v in parts]
        except ValueError:
            values = []
        if len(values) != 8:
            raise LogError(f"{path}:{i}: expected 8 numbers (timestamp tx ty tz qx qy qz qw), got {text[:80]!r}")
        rows.append(values)
    a = np.array(rows, np.float64).reshape(-1, 8)
    return TumTrajectory(a[:, 0], a[:, 1:4], a[:, [7, 4, 5, 6]])
