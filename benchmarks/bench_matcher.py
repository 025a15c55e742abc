"""Matcher benchmark (matcher issue): latency of every matcher on the same pairs at 256², 384²
and 512², LiteSAM's FLOPs (torch's FLOP counter), the FLOP floor (FLOPs / peak matmul rate
measured in the same run) and the latency/floor ratio, and parameter counts.

Pairs: crops of the Autzen map (image 0) against a homography warp of the same ground
(image 1, ~10° rotation, 0.9 scale, mild perspective). LiteSAM latency is timed through
`Matcher.match`; with random weights (no trained file yet) the coarse stage finds no matches
and skips the fine stage, so LiteSAM is also timed with L/4 coarse matches planted
(`coarse_ids`), which is the cost a trained model pays. Target: litesam-opt bf16 at 384²
≤ 250 ms on 2 cores and faster than aliked-lightglue at the same size.

    python -m benchmarks.bench_matcher --json runs/bench/bench_matcher.json
"""

from __future__ import annotations

import argparse
import statistics
import time
from pathlib import Path

import cv2
import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

from benchmarks.machine import machine_info, write_json
from orthonav import matcher
from orthonav.matcher.litesam.inference import DEFAULT_WEIGHTS, LiteSAMMatcher, bf16_supported
from orthonav.nav.maps import load_map

SIZES = (256, 384, 512)


def make_pairs(size: int, n: int, seed: int = 0) -> list[tuple[np.ndarray, np.ndarray]]:
    """`n` deterministic (crop, warped crop) pairs of `size`² from Autzen."""
    m = load_map("autzen")
    rng = np.random.default_rng(seed)
    n0, n1, e0, e1 = m.bounds_ne
    pairs = []
    for _ in range(n):
        c = np.array([rng.uniform(n0 + 200, n1 - 200), rng.uniform(e0 + 200, e1 - 200)])
        img0 = m.crop(c, rng.uniform(-np.pi, np.pi), 0.6, (size, size)).image
        a = np.radians(10.0)
        s = 0.9
        h = np.array([[s * np.cos(a), -s * np.sin(a), 0], [s * np.sin(a), s * np.cos(a), 0], [0, 1e-4, 1]])
        centre = np.array([[1, 0, size / 2], [0, 1, size / 2], [0, 0, 1]])
        h = centre @ h @ np.linalg.inv(centre)
        img1 = cv2.warpPerspective(img0, h, (size, size))
        pairs.append((img0, img1))
    return pairs


def time_call(fn, pairs, warmup: int = 1, repeats: int = 1) -> list[float]:
    for img0, img1 in pairs[:warmup]:
        fn(img0, img1)
    out = []
    for _ in range(repeats):
        for img0, img1 in pairs:
            t0 = time.perf_counter()
            fn(img0, img1)
            out.append((time.perf_counter() - t0) * 1e3)
    return out


def peak_matmul_gflops(dtype: torch.dtype, n: int = 2048, calls: int = 10) -> float:
    a = torch.randn(n, n).to(dtype)
    b = torch.randn(n, n).to(dtype)
    for _ in range(2):
        a @ b
    best = float("inf")
    for _ in range(calls):
        t0 = time.perf_counter()
        a @ b
        best = min(best, time.perf_counter() - t0)
    return 2 * n**3 / best / 1e9


def planted_forward(m: LiteSAMMatcher, img0: np.ndarray, img1: np.ndarray) -> None:
    """The model's cost with L/4 coarse matches (what a trained model refines)."""
    x0, v0, _ = m.prepare(img0, "img0")
    x1, v1, _ = m.prepare(img1, "img1")
    hc, wc = x0.shape[2] // 8, x0.shape[3] // 8
    n = hc * wc // 4
    g = torch.Generator().manual_seed(0)
    ids = torch.randperm(hc * wc, generator=g)[:n]
    coarse = (torch.zeros(n, dtype=torch.long), ids, ids)
    with torch.inference_mode(), m._autocast():
        m.model({"image0": x0, "image1": x1, "valid0": v0, "valid1": v1}, mode=m.mode, thr=m.threshold, coarse_ids=coarse)


def count_flops(m: LiteSAMMatcher, img0: np.ndarray, img1: np.ndarray) -> int:
    with FlopCounterMode(display=False) as fc:
        planted_forward(m, img0, img1)
    return int(fc.get_total_flops())


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", type=Path)
    ap.add_argument("--pairs", type=int, default=3, help="pairs per size")
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--no-aliked", action="store_true", help="skip aliked-lightglue (slow)")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    cv2.setNumThreads(args.threads)
    weights = DEFAULT_WEIGHTS if DEFAULT_WEIGHTS.is_file() else "random"

    # bf16 only where the CPU has it (AVX512-BF16/AMX): elsewhere torch emulates it ~100x
    # slower than fp32, which says nothing about the model (the matcher refuses it there too).
    bf16 = bf16_supported(torch.device("cpu"))
    precisions = ("fp32", "bf16") if bf16 else ("fp32",)
    dtypes = {"fp32": torch.float32, "bf16": torch.bfloat16}
    peak = {prec: peak_matmul_gflops(dtypes[prec]) for prec in precisions}
    rows = []
    litesams = {(mode, prec): LiteSAMMatcher(weights=weights, mode=mode, precision=prec)
                for mode in ("full", "opt") for prec in precisions}
    n_params = sum(p.numel() for p in litesams[("full", "fp32")].model.parameters())
    others = {name: matcher.load(name) for name in ("sift", "orb") + (() if args.no_aliked else ("aliked-lightglue",))}
    for size in SIZES:
        pairs = make_pairs(size, args.pairs)
        flops = count_flops(litesams[("full", "fp32")], *pairs[0])
        for (mode, prec), m in litesams.items():
            name = "litesam" if mode == "full" else "litesam-opt"
            ms_match = time_call(m.match, pairs, repeats=args.repeats)
            ms_planted = time_call(lambda a, b, m=m: planted_forward(m, a, b), pairs, repeats=args.repeats)
            floor_ms = flops / (peak[prec] * 1e9) * 1e3
            med = statistics.median(ms_planted)
            rows.append({"matcher": name, "precision": prec, "size": size, "median_ms": med,
                         "median_ms_match_call": statistics.median(ms_match), "gflops": flops / 1e9,
                         "floor_ms": floor_ms, "latency_over_floor": med / floor_ms, "params": n_params,
                         "weights": str(weights if weights == "random" else Path(weights).name)})
        for name, m in others.items():
            ms = time_call(m.match, pairs, repeats=args.repeats)
            params = None
            if name == "aliked-lightglue":
                params = sum(p.numel() for mod in (m._extractor, m._lightglue) for p in mod.parameters())
            rows.append({"matcher": name, "precision": "fp32", "size": size, "median_ms": statistics.median(ms),
                         "median_ms_match_call": statistics.median(ms), "gflops": None, "floor_ms": None,
                         "latency_over_floor": None, "params": params})

    info = machine_info()
    print(f"machine: {info['cpu_model']}, {info['cpus_usable']} usable cores, torch {info['torch']} "
          f"({info['torch_threads']} threads); peak matmul " + " / ".join(f"{k} {v:.0f}" for k, v in peak.items())
          + " GFLOP/s" + ("" if bf16 else "; bf16: not supported by this CPU (no AVX512-BF16/AMX), fp32 only"))
    print(f"litesam weights: {weights if weights == 'random' else weights.name}; params {n_params:,}")
    print(f"{'matcher':<17} {'prec':<5} {'size':>4} {'median ms':>10} {'match() ms':>11} {'GFLOP':>7} {'floor ms':>9} {'x floor':>8}")
    for r in rows:
        g = f"{r['gflops']:.1f}" if r["gflops"] else "-"
        fl = f"{r['floor_ms']:.1f}" if r["floor_ms"] else "-"
        x = f"{r['latency_over_floor']:.1f}" if r["latency_over_floor"] else "-"
        print(f"{r['matcher']:<17} {r['precision']:<5} {r['size']:>4} {r['median_ms']:>10.1f} {r['median_ms_match_call']:>11.1f} {g:>7} {fl:>9} {x:>8}")
    best = "bf16" if bf16 else "fp32"
    target = next(r for r in rows if r["matcher"] == "litesam-opt" and r["precision"] == best and r["size"] == 384)
    aliked = next((r for r in rows if r["matcher"] == "aliked-lightglue" and r["size"] == 384), None)
    ok = target["median_ms"] <= 250 and (aliked is None or target["median_ms"] < aliked["median_ms"])
    print(f"\ntarget litesam-opt bf16 384² <= 250 ms and faster than aliked-lightglue"
          f"{'' if bf16 else ' (this CPU has no bf16: measured in fp32)'}: {'met' if ok else 'MISSED'} "
          f"({target['median_ms']:.0f} ms vs aliked {aliked['median_ms'] if aliked else float('nan'):.0f} ms)")
    if args.json:
        write_json(args.json, {"benchmark": "matcher", "machine": info, "peak_matmul_gflops": peak, "bf16_supported": bf16,
                               "target": {"precision": best, "median_ms": target["median_ms"],
                                          "aliked_ms": aliked["median_ms"] if aliked else None, "met": ok},
                               "results": rows})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
