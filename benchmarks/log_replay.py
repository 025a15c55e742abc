"""Replay of real autopilot logs: our estimators on each log's own IMU, baro and heading with its
GPS cut in a window, scored against the fixes that were cut (what `orthonav import-log` then
`orthonav replay` do). The logs are the real ones the tests use (tests/logs/data/SOURCE.md): a
PX4 log of a parked vehicle and an ArduPilot SITL copter flight, as telemetry (.tlog) and as
its DataFlash log (.bin). With no camera, the figure inside a window is how far IMU + baro +
heading alone carry the estimate on that autopilot's sensors, and whether its covariance says so.

    python -m benchmarks.log_replay --json benchmarks/results/log_replay.json
"""

from __future__ import annotations

import argparse
import math
import tempfile
import time
from pathlib import Path

from benchmarks.machine import machine_info, write_json
from orthonav.logs.reader import read_flight
from orthonav.scenarios.log_replay import import_for_replay, log_metrics, replay_log, replay_settings

DATA = Path("tests/logs/data")  # relative to the repository root, as the command names it
# (log, GPS-denied window in s from the log's first sample): the SITL windows are 40 s of the
# flight's square pattern; the PX4 log is 6.5 s long, parked.
CASES = (
    ("sitl_copter.tlog", (70.0, 110.0)),
    ("sitl_copter.bin", (30.0, 70.0)),
    ("px4_sample_log_small.ulg", (3.0, math.inf)),
)
ESTIMATORS = ("gtsam", "ekf")
KEYS = ("status", "kind", "duration_s", "n_epochs", "rmse_h_m", "rmse_3d_m", "max_err_h_m", "final_err_h_m",
        "drift_rate_mps", "nees_pos_mean", "realtime_factor", "wall_s")


def run(root: Path) -> list[dict]:
    rows = []
    with tempfile.TemporaryDirectory(prefix="orthonav-log-replay-") as tmp:
        for name, window in CASES:
            out = Path(tmp) / f"{name}.mcap"
            t0 = time.perf_counter()
            imported = import_for_replay(root / DATA / name, out, [window])
            import_s = time.perf_counter() - t0
            flight = read_flight(out)
            for est in ESTIMATORS:
                m = log_metrics(replay_log(flight, replay_settings(flight, [f'estimator.name="{est}"'])))
                rows.append({"log": name, "estimator": est, "gps_denied": m["gps_denied"], "imu_rate_hz": imported.stats.get(
                    "imu_rate_hz"), "imu_source": imported.notes.get("imu_source"), "import_s": import_s,
                    **{k: m[k] for k in KEYS}})
                print(f"{name} {est}: {m['status']}, RMSE_h {m['rmse_h_m']:.2f} m over {m['n_epochs']} GPS epochs, "
                      f"max {m['max_err_h_m']:.2f} m, NEES {m['nees_pos_mean']:.2f}, {m['realtime_factor']:.1f}x real time")
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", type=Path, required=True, help="where to write the results")
    args = ap.parse_args(argv)
    root = Path(__file__).resolve().parents[1]
    rows = run(root)
    write_json(args.json, {"benchmark": "log_replay", "machine": machine_info(),
                           "command": "python -m benchmarks.log_replay --json " + str(args.json), "rows": rows})
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
