"""The foundation demo: fly the demo route with the truth autopilot and write what the
simulated world produces (truth track, sensor streams, a few rendered frames).

It exists so a new user sees every simulated component working in a minute; the closed-loop
runner (`orthonav run`) supersedes it once GPS-denied navigation is in the loop.
"""

from __future__ import annotations

import csv
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from nav.errors import ConfigError
from nav.maps import load_map
from nav.messages import BaroSample, CameraFrame, GpsFix, HeadingSample, ImuSample, TruthState
from nav.rotation import euler_from_quat
from nav.validate import positive
from sim.camera import CameraConfig, CameraRenderer
from sim.effects import effects_preset
from sim.flight import FlightSim
from sim.routes import racetrack
from sim.sensors import SensorSuite


@dataclass(frozen=True)
class DemoResult:
    out_dir: Path
    duration_s: float
    wall_s: float
    n_truth: int
    counts: dict[str, int]
    cross_track_rms_m: float
    cross_track_max_m: float
    frames: list[Path]


def _write_csv(path: Path, header: list[str], rows: list[list[float]]) -> None:
    with path.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(header)
        w.writerows([[f"{x:.9g}" if isinstance(x, float) else x for x in row] for row in rows])


def run_demo(out_dir: str | Path, duration_s: float = 60.0, seed: int = 0, frame_every_s: float = 10.0) -> DemoResult:
    """Fly a J3Cub racetrack over Autzen for `duration_s` and write CSVs and frames to `out_dir`."""
    duration = positive(duration_s, "duration_s", ConfigError)
    every = positive(frame_every_s, "frame_every_s", ConfigError)
    out = Path(out_dir)
    (out / "frames").mkdir(parents=True, exist_ok=True)
    (out / "frames_effects").mkdir(parents=True, exist_ok=True)

    the_map = load_map("autzen")
    route = racetrack((0.0, 0.0), length_m=500.0, turn_radius_m=180.0, heading_rad=0.0, height_agl_m=150.0)
    sim = FlightSim.from_route(route, the_map, seed=seed)
    plain = CameraRenderer(the_map, config=CameraConfig(rate_hz=1.0 / every), seed=seed)
    hazy = CameraRenderer(the_map, config=CameraConfig(rate_hz=1.0 / every, effects=effects_preset("harsh")), seed=seed,
                          name="camera_effects")
    sensors = SensorSuite.build(seed, extra=[plain, hazy])
    folders = {"camera": "frames", "camera_effects": "frames_effects"}

    truth_rows, imu_rows, gps_rows, baro_rows, head_rows = [], [], [], [], []
    frames: list[Path] = []
    t0 = time.perf_counter()
    truths: list[TruthState] = []
    n_steps = int(round(duration / sim.aircraft.dt))
    for _ in range(n_steps):
        truth = sim.step()
        truths.append(truth)
        for name, msg in sensors.step_named(truth):
            if isinstance(msg, ImuSample):
                imu_rows.append([msg.t, *msg.specific_force.tolist(), *msg.angular_rate.tolist()])
            elif isinstance(msg, GpsFix):
                gps_rows.append([msg.t, *msg.position_ned.tolist(), *msg.velocity_ned.tolist()])
            elif isinstance(msg, BaroSample):
                baro_rows.append([msg.t, msg.height_m])
            elif isinstance(msg, HeadingSample):
                head_rows.append([msg.t, msg.yaw_rad])
            elif isinstance(msg, CameraFrame):
                path = out / folders[name] / f"frame_{msg.t:06.1f}s.png"
                img = msg.image if msg.image.ndim == 2 else cv2.cvtColor(msg.image, cv2.COLOR_RGB2BGR)
                cv2.imwrite(str(path), img)
                frames.append(path)
    wall = time.perf_counter() - t0

    for s in truths[:: max(1, int(round(0.1 / sim.aircraft.dt)))]:  # truth at 10 Hz
        r, p, y = euler_from_quat(s.attitude)
        truth_rows.append([s.t, s.lat_deg, s.lon_deg, s.height_m, *s.position_ned.tolist(), *s.velocity_ned.tolist(),
                           math.degrees(r), math.degrees(p), math.degrees(y), s.airspeed_mps, s.height_agl_m])
    _write_csv(out / "truth.csv", ["t_s", "lat_deg", "lon_deg", "height_wgs84_m", "north_m", "east_m", "down_m", "vn_mps",
                                   "ve_mps", "vd_mps", "roll_deg", "pitch_deg", "yaw_deg", "airspeed_mps", "height_agl_m"], truth_rows)
    _write_csv(out / "imu.csv", ["t_s", "fx", "fy", "fz", "wx", "wy", "wz"], imu_rows)
    _write_csv(out / "gps.csv", ["t_s", "north_m", "east_m", "down_m", "vn_mps", "ve_mps", "vd_mps"], gps_rows)
    _write_csv(out / "baro.csv", ["t_s", "height_m"], baro_rows)
    _write_csv(out / "heading.csv", ["t_s", "yaw_rad"], head_rows)

    ne = np.array([s.position_ned[:2] for s in truths])
    xt = np.abs(sim.autopilot.path.cross_track(ne)) if hasattr(sim.autopilot, "path") else np.zeros(len(ne))
    settled = xt[len(xt) // 6 :]
    counts = {"truth": len(truth_rows), "imu": len(imu_rows), "gps": len(gps_rows), "baro": len(baro_rows),
              "heading": len(head_rows), "frames": len(frames)}
    result = DemoResult(out, duration, wall, len(truths), counts, float(np.sqrt(np.mean(settled**2))), float(settled.max()), frames)
    summary = {"duration_s": duration, "wall_s": round(wall, 3), "realtime_factor": round(duration / wall, 1), "counts": counts,
               "cross_track_rms_m": round(result.cross_track_rms_m, 2), "cross_track_max_m": round(result.cross_track_max_m, 2),
               "seed": seed, "map": "autzen", "aircraft": sim.aircraft.spec.name, "route": route.name,
               "note": "heights are metres above the WGS84 ellipsoid (no geoid model)"}
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return result
