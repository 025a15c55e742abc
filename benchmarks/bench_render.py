"""Camera rendering benchmark: median ms per frame, flat (Autzen) and DEM (Vienna), with and
without appearance effects, plus the effects alone.

Run alone:  python -m benchmarks.bench_render --json runs/bench/bench_render.json
From benchmarks/bench_sim.py:  `run_render_bench(...)` returns the rows and `machine_info()`
the machine record; `print_table(rows)` prints them.
Target (foundation issue): <= 15 ms per 640x480 frame on 2 cores, flat ground, no effects.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from benchmarks.machine import machine_info
from orthonav.nav.camera import PinholeCamera
from orthonav.nav.maps import load_map
from orthonav.nav.rotation import quat_from_euler
from orthonav.sim.camera import CameraConfig, CameraRenderer
from orthonav.sim.effects import EffectsConfig, effects_preset

# "All effects on": the harsh preset.
FULL_EFFECTS = effects_preset("harsh")


@dataclass(frozen=True)
class Case:
    name: str
    map_name: str
    terrain: str
    gray: bool = False
    effects: EffectsConfig = EffectsConfig()


CASES = (
    Case("flat", "autzen", "flat"),
    Case("flat gray", "autzen", "flat", gray=True),
    Case("flat + effects", "autzen", "flat", effects=FULL_EFFECTS),
    Case("dem", "vienna", "dem"),
    Case("dem + effects", "vienna", "dem", effects=FULL_EFFECTS),
)


def _poses(n: int, seed: int, height: float) -> list[tuple[np.ndarray, np.ndarray]]:
    """A wandering flight over the middle of the map: small roll/pitch, any heading."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        pos = np.array([rng.uniform(-80, 80), rng.uniform(-80, 80), -height])
        roll, pitch = np.radians(rng.uniform(-15, 15, 2))
        out.append((pos, quat_from_euler(roll, pitch, rng.uniform(-np.pi, np.pi))))
    return out


def time_case(case: Case, repeats: int = 40, warmup: int = 3, height: float = 150.0) -> dict:
    ortho = load_map(case.map_name)
    renderer = CameraRenderer(ortho, PinholeCamera(), CameraConfig(gray=case.gray, terrain=case.terrain, effects=case.effects), seed=1)
    poses = _poses(repeats + warmup, 0, height)
    times = []
    for i, (pos, q) in enumerate(poses):
        t0 = time.perf_counter()
        renderer.render(pos, q)
        if i >= warmup:
            times.append(time.perf_counter() - t0)
    ms = np.array(times) * 1e3
    return {"case": case.name, "map": case.map_name, "terrain": case.terrain, "gray": case.gray, "effects": case.effects.active,
            "size": [renderer.camera.width, renderer.camera.height], "repeats": repeats,
            "median_ms": float(np.median(ms)), "p90_ms": float(np.percentile(ms, 90)), "min_ms": float(ms.min())}  # fmt: skip


def time_effects_alone(repeats: int = 40) -> dict:
    img = np.ascontiguousarray(load_map("autzen").rgb[1500:1980, 900:1540])
    rng = np.random.default_rng(0)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        FULL_EFFECTS.apply(img, rng)
        times.append(time.perf_counter() - t0)
    ms = np.array(times) * 1e3
    return {"case": "effects only", "map": "autzen", "terrain": "-", "gray": False, "effects": True, "size": [640, 480],
            "repeats": repeats, "median_ms": float(np.median(ms)), "p90_ms": float(np.percentile(ms, 90)), "min_ms": float(ms.min())}  # fmt: skip


def run_render_bench(repeats: int = 40, threads: int | None = 2) -> list[dict]:
    """All cases; `threads` sets OpenCV's thread count (the project's budget is 2 cores)."""
    if threads is not None:
        cv2.setNumThreads(threads)
    return [time_case(c, repeats) for c in CASES] + [time_effects_alone(repeats)]


def print_table(rows: list[dict]) -> None:
    print(f"{'case':<16} {'map':<7} {'size':>8} {'median ms':>10} {'p90 ms':>8} {'min ms':>8}")
    for r in rows:
        size = f"{r['size'][0]}x{r['size'][1]}"
        print(f"{r['case']:<16} {r['map']:<7} {size:>8} {r['median_ms']:>10.2f} {r['p90_ms']:>8.2f} {r['min_ms']:>8.2f}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", type=Path, help="write results and machine info here")
    ap.add_argument("--repeats", type=int, default=40)
    ap.add_argument("--threads", type=int, default=2, help="OpenCV threads (default 2, the project budget)")
    args = ap.parse_args(argv)
    rows = run_render_bench(args.repeats, args.threads)
    info = machine_info()
    print(f"machine: {info['cpu_model']}, {info['cpus_usable']} usable cores, OpenCV {info['opencv']} ({info['opencv_threads']} threads)")
    print_table(rows)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"benchmark": "render", "machine": info, "results": rows}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
