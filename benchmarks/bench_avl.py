"""AVL benchmark (relocalization issue): the paper's Table 4 protocol on a shipped map — hit rate
within 5/10/30 m, RMSE@30, matches and time per frame for priors off by 0–150 / 150–300 /
300–600 m (plus 0–50 m, the one-crop path), and time per frame against the search radius.
The logic is scenarios.avl_bench (also `orthonav avl-bench`); this script adds the machine record.

    python -m benchmarks.bench_avl --map autzen --matchers sift,orb --frames 50 --json runs/bench/bench_avl_autzen.json
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from benchmarks.machine import machine_info
from orthonav.scenarios.avl_bench import AvlConfig, run_avl_bench, write_json


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--map", default="autzen", help="shipped map name or GeoTIFF path")
    ap.add_argument("--matchers", default="sift,orb", help="comma-separated matcher names")
    ap.add_argument("--frames", type=int, default=50, help="frames per band")
    ap.add_argument("--bands", default="near,easy,moderate,hard")
    ap.add_argument("--agl", type=float, default=75.0)
    ap.add_argument("--effects", default="random")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--litesam-weights", default=None)
    ap.add_argument("--json", type=Path, default=None, help="write results here (plot beside it)")
    args = ap.parse_args(argv)
    cfg = AvlConfig(frames=args.frames, bands=tuple(args.bands.split(",")), agl_m=args.agl, effects=args.effects, seed=args.seed)
    report = run_avl_bench(args.map, args.matchers.split(","), cfg, litesam_weights=args.litesam_weights, threads=args.threads,
                           plot_path=args.json.with_suffix(".png") if args.json else None, progress=sys.stderr.isatty(),
                           log=lambda m: print(m, file=sys.stderr))
    report["machine"] = machine_info()
    print(report["table"])
    if args.json:
        write_json(report, args.json)
    return report


if __name__ == "__main__":
    main()
