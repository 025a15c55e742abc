"""Simulator benchmark (foundation issue): how fast the simulated world runs on this machine.

`sim_realtime_factor`: simulated seconds per wall second of JSBSim + our autopilot + the
IMU (200 Hz), GPS (5 Hz), baro (20 Hz) and heading (10 Hz) sensors, for the fixed-wings
(J3Cub, c172x) and the multirotor (F450) flying a closed racetrack over Autzen.
`render_ms_640x480`: median camera render time, with and without appearance effects.
Targets on 2 cores: sim >= 100x real time, render <= 15 ms per frame.

    python -m benchmarks.bench_sim --json runs/bench/bench_sim.json
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import jsbsim  # noqa: F401  (imported so the machine record names its version)

from benchmarks.bench_render import print_table, run_render_bench
from benchmarks.machine import machine_info
from orthonav.nav.maps import load_map
from orthonav.sim.flight import FlightSim
from orthonav.sim.routes import racetrack
from orthonav.sim.sensors import SensorSuite

VEHICLES = {
    # aircraft: (route, speed override)
    "J3Cub": (dict(length_m=500.0, turn_radius_m=180.0, height_agl_m=150.0), None),
    "c172x": (dict(length_m=400.0, turn_radius_m=250.0, height_agl_m=200.0), None),
    "F450": (dict(length_m=300.0, turn_radius_m=60.0, height_agl_m=60.0), None),
}


def time_flight(aircraft: str, duration_s: float, seed: int = 0, sensors: bool = True) -> dict:
    """Wall time of `duration_s` simulated seconds; truth built every step (as the sensors need)."""
    the_map = load_map("autzen")
    route_kw, speed = VEHICLES[aircraft]
    route = racetrack((0.0, 0.0), heading_rad=0.0, **route_kw)
    sim = FlightSim.from_route(route, the_map, aircraft=aircraft, seed=seed, speed_mps=speed)
    suite = SensorSuite.build(seed) if sensors else None
    n = int(round(duration_s / sim.aircraft.dt))
    n_msgs = 0
    t0 = time.perf_counter()
    for _ in range(n):
        truth = sim.step()
        if suite is not None:
            n_msgs += len(suite.step(truth))
    wall = time.perf_counter() - t0
    return {"aircraft": aircraft, "sensors": sensors, "sim_s": duration_s, "wall_s": wall,
            "realtime_factor": duration_s / wall, "jsbsim_hz": 1.0 / sim.aircraft.dt, "messages": n_msgs}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", type=Path, help="write results and machine info here")
    ap.add_argument("--duration", type=float, default=120.0, help="simulated seconds per vehicle")
    ap.add_argument("--repeats", type=int, default=40, help="render repeats per case")
    args = ap.parse_args(argv)

    flights = []
    for aircraft in VEHICLES:
        for sensors in (False, True):
            flights.append(time_flight(aircraft, args.duration, sensors=sensors))
    renders = run_render_bench(args.repeats, threads=2)
    info = machine_info()

    print(f"machine: {info['cpu_model']}, {info['cpus_usable']} usable cores")
    print(f"{'aircraft':<8} {'sensors':<8} {'sim s':>6} {'wall s':>7} {'x real time':>12}")
    for f in flights:
        print(f"{f['aircraft']:<8} {str(f['sensors']):<8} {f['sim_s']:>6.0f} {f['wall_s']:>7.2f} {f['realtime_factor']:>12.0f}")
    print()
    print_table(renders)

    by = {(r["case"]): r for r in renders}
    summary = {
        "sim_realtime_factor": {f["aircraft"]: round(f["realtime_factor"], 1) for f in flights if f["sensors"]},
        "sim_realtime_factor_no_sensors": {f["aircraft"]: round(f["realtime_factor"], 1) for f in flights if not f["sensors"]},
        "render_ms_640x480": {"flat": by["flat"]["median_ms"], "flat_effects": by["flat + effects"]["median_ms"],
                              "dem": by["dem"]["median_ms"], "dem_effects": by["dem + effects"]["median_ms"]},
        "targets": {"sim_realtime_factor_min": 100.0, "render_ms_max": 15.0},
    }
    ok_sim = all(v >= 100 for v in summary["sim_realtime_factor"].values())
    ok_render = summary["render_ms_640x480"]["flat"] <= 15.0
    print(f"\nsim >= 100x: {'met' if ok_sim else 'MISSED'} {summary['sim_realtime_factor']}")
    print(f"render <= 15 ms (flat, no effects): {'met' if ok_render else 'MISSED'} ({summary['render_ms_640x480']['flat']:.1f} ms)")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"benchmark": "sim", "machine": info, "summary": summary, "flights": flights,
                                         "renders": renders}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
