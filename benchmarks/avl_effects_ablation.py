"""Which camera effect costs a matcher its AVL hits: one band of the AVL benchmark with a
sim.effects preset, then with each of its effects taken out in turn, and with each alone.

The "harsh" preset broke LiteSAM's 128 px coarse search (Vienna hard band 54 % hits, SIFT 90 %);
this names the effect that did it, so the training mix (or the search frame) can be aimed at it.
Same frames, priors and seeds as `orthonav avl-bench` (scenarios.avl_bench).

    python -m benchmarks.avl_effects_ablation --map vienna --matchers litesam --no-retry --json runs/bench/ablation.json
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

from benchmarks.machine import machine_info
from orthonav.matcher.relocalize import RelocalizerConfig
from orthonav.nav.errors import OrthonavError
from orthonav.scenarios.avl_bench import AvlConfig, run_avl_bench
from orthonav.sim.effects import EffectsConfig, effects_preset

EFFECTS = [f.name for f in dataclasses.fields(EffectsConfig)]


def variants(preset: str) -> dict[str, EffectsConfig]:
    """The preset, the preset without each effect it turns on, and each such effect alone."""
    base, off = effects_preset(preset), EffectsConfig()
    on = [n for n in EFFECTS if getattr(base, n) != getattr(off, n)]
    out = {preset: base}
    out |= {f"{preset} - {n}": dataclasses.replace(base, **{n: getattr(off, n)}) for n in on}
    out |= {f"{n} only": dataclasses.replace(off, **{n: getattr(base, n)}) for n in on}
    return out


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--map", default="vienna", help="shipped map name or GeoTIFF path")
    ap.add_argument("--matchers", default="litesam", help="comma-separated matcher names")
    ap.add_argument("--preset", default="harsh", help="sim.effects preset to take apart")
    ap.add_argument("--band", default="hard")
    ap.add_argument("--frames", type=int, default=50)
    ap.add_argument("--only", default=None, help="comma-separated variant names to run (default: all)")
    ap.add_argument("--no-retry", action="store_true", help="no second search pass (diagnose the first pass alone)")
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--json", type=Path, default=None)
    args = ap.parse_args(argv)
    try:
        todo = variants(args.preset)
    except OrthonavError as exc:
        ap.error(str(exc))
    if args.only:
        names = [n.strip() for n in args.only.split(",")]
        unknown = [n for n in names if n not in todo]
        if unknown:
            ap.error(f"--only: unknown variant(s) {unknown}; expected names from {list(todo)}")
        todo = {n: todo[n] for n in names}
    reloc = RelocalizerConfig(retry_frame_px=None) if args.no_retry else RelocalizerConfig()
    rows = []
    print(f"{'effects':<22}{'matcher':<14}{'hit@30':>7}{'t med s':>8}  rejections")
    for name, fx in todo.items():
        try:
            cfg = AvlConfig(frames=args.frames, bands=(args.band,), effects=fx, relocalizer=reloc)
            rep = run_avl_bench(args.map, args.matchers.split(","), cfg, threads=args.threads, log=lambda m: None)
        except OrthonavError as exc:
            ap.error(str(exc))
        for r in rep["rows"]:
            rows.append({"effects": name, **r})
            if "error" in r:
                print(f"{name:<22}{r['matcher']:<14} unavailable: {r['error']}")
                continue
            print(f"{name:<22}{r['matcher']:<14}{100 * r['hit30']:>7.0f}{r['t_median_s']:>8.2f}  {r['rejections']}", flush=True)
    report = {"settings": {"map": args.map, "preset": args.preset, "band": args.band, "frames": args.frames,
                           "retry": not args.no_retry, "variants": {n: dataclasses.asdict(v) for n, v in todo.items()}},
              "rows": rows, "machine": machine_info()}
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=1))
    return report


if __name__ == "__main__":
    main()
