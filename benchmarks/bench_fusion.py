"""Fusion benchmark (issue 4): cost of one absolute-fix update as the graph grows, and the
accuracy/consistency of the same run.

One long synthetic flight per estimator (industrial IMU at 100 Hz, fixes sigma 3 m at 2 Hz,
one keyframe per fix): `update_ms` is the wall time of push(fix) (gate + factor/update +
marginals for GTSAM, gate + Kalman update for the EKF) over the 50 fixes before the graph
reaches each size. iSAM2 keeps the whole graph (GTSAM's relinearization defaults; `isam2_eager`
relinearizes like the fixed-lag default, up to --eager-max); the fixed-lag smoother (lag
10 s) keeps a bounded window, so its cost should stay flat. Target: fixed-lag < 5 ms at 1000 keyframes.

    python -m benchmarks.bench_fusion --json runs/bench/bench_fusion.json [--sizes 100 1000 5000]
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from importlib.metadata import version
from pathlib import Path

import gtsam  # noqa: F401  (imported so the machine record names it)
import numpy as np

from benchmarks.machine import machine_info
from orthonav.nav.estimators.base import EstimatorConfig
from orthonav.nav.estimators.ekf import EkfEstimator
from orthonav.nav.estimators.gtsam_estimator import GtsamConfig, GtsamEstimator
from orthonav.nav.imu_model import imu_preset
from orthonav.nav.metrics import error_stats, nees
from orthonav.nav.synthetic_flight import Flight, drawn_prior, fixes, imu_samples

IMU_RATE, FIX_RATE, FIX_SIGMA, WINDOW = 100.0, 2.0, 3.0, 50
ESTIMATORS = {
    "isam2": lambda cfg: GtsamEstimator(cfg, GtsamConfig(smoother="isam2", keyframe_interval_s=0.75)),
    # Eager relinearization on the full graph (the fixed-lag default), for contrast: O(graph).
    "isam2_eager": lambda cfg: GtsamEstimator(cfg, GtsamConfig(smoother="isam2", keyframe_interval_s=0.75,
                                                               relinearize_threshold=0.01, relinearize_skip=1)),
    "fixed_lag": lambda cfg: GtsamEstimator(cfg, GtsamConfig(smoother="fixed_lag", lag_s=10.0, keyframe_interval_s=0.75)),
    "ekf": EkfEstimator,
}


def run_one(name: str, n_fixes: int, sizes: list[int], seed: int = 0) -> dict:
    flight, noise, rng = Flight(), imu_preset("industrial"), np.random.default_rng(seed)
    duration = n_fixes / FIX_RATE + 1.0
    imu, _ = imu_samples(flight, 0.0, duration, IMU_RATE, noise, rng)
    fix_list = fixes(flight, np.arange(1, n_fixes + 1) / FIX_RATE, FIX_SIGMA, rng)
    est = ESTIMATORS[name](EstimatorConfig(imu=noise, init=drawn_prior(flight, rng), max_latency_s=0.0,
                                           fix_timeout_s=1e9))
    fix_ms, keyframes, imu_s, est_s = [], [], 0.0, 0.0
    errs, covs = [], []
    k = 0
    every = int(IMU_RATE)
    for i, s in enumerate(imu):
        t0 = time.perf_counter()
        est.push(s)
        imu_s += time.perf_counter() - t0
        while k < len(fix_list) and fix_list[k].t <= s.t + 1e-9:
            t0 = time.perf_counter()
            est.push(fix_list[k])
            fix_ms.append(1e3 * (time.perf_counter() - t0))
            keyframes.append(est.keyframes() if name != "ekf" else k + 1)
            k += 1
        if (i + 1) % every == 0:
            t0 = time.perf_counter()
            e = est.estimate(s.t)
            est_s += time.perf_counter() - t0
            errs.append(e.position_ned - flight.position(s.t)[0])
            covs.append(e.covariance[:3, :3])
    fix_ms, keyframes = np.array(fix_ms), np.array(keyframes)
    rows = []
    for size in sizes:
        idx = np.nonzero(np.arange(1, len(fix_ms) + 1) <= size)[0][-WINDOW:]
        rows.append({"estimator": name, "graph_keyframes": int(keyframes[idx[-1]]) if name != "ekf" else None,
                     "fixes_so_far": int(idx[-1] + 1), "update_ms_median": float(np.median(fix_ms[idx])),
                     "update_ms_p95": float(np.percentile(fix_ms[idx], 95))})
    errs, covs = np.array(errs), np.array(covs)
    keep = slice(15, None)  # after convergence from the prior
    return {
        "rows": rows,
        "imu_push_us": 1e6 * imu_s / len(imu),
        "estimate_us": 1e6 * est_s / max(len(errs), 1),
        "rmse_h_m": error_stats(errs[keep], np.zeros_like(errs[keep])).rmse_h,
        "nees_mean": float(np.mean(nees(errs[keep], covs[keep]))),
        "fixes_accepted": int(est.log.accepted["fix"]),
        "fixes_rejected": int(est.log.n_rejected("fix")),
        "status": est.estimate().status.value,
    }


def print_table(results: dict) -> None:
    print(f"{'estimator':<10} {'keyframes':>9} {'update ms (median)':>19} {'p95':>7}")
    for name, res in results.items():
        for r in res["rows"]:
            kf = r["graph_keyframes"] if r["graph_keyframes"] is not None else "-"
            print(f"{name:<10} {kf:>9} {r['update_ms_median']:>19.2f} {r['update_ms_p95']:>7.2f}")
    print(f"\n{'estimator':<10} {'IMU push us':>11} {'estimate us':>11} {'hRMSE m':>8} {'NEES':>6} {'fixes ok/rej':>13}")
    for name, res in results.items():
        print(f"{name:<10} {res['imu_push_us']:>11.1f} {res['estimate_us']:>11.1f} {res['rmse_h_m']:>8.2f} "
              f"{res['nees_mean']:>6.2f} {res['fixes_accepted']:>7}/{res['fixes_rejected']}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", type=Path, required=True, help="where to write the results")
    ap.add_argument("--sizes", type=int, nargs="+", default=[100, 1000, 5000], help="graph sizes (keyframes)")
    ap.add_argument("--estimators", nargs="+", default=list(ESTIMATORS), choices=list(ESTIMATORS))
    ap.add_argument("--eager-max", type=int, default=1000, help="largest size run for isam2_eager (its cost grows)")
    args = ap.parse_args(argv)
    sizes = sorted(args.sizes)
    if sizes[0] < WINDOW:
        ap.error(f"--sizes: each size must be >= {WINDOW} (the timing window)")
    results = {}
    for name in args.estimators:
        t0 = time.perf_counter()
        run_sizes = [n for n in sizes if n <= args.eager_max] if name == "isam2_eager" else sizes
        if not run_sizes:
            continue
        results[name] = run_one(name, run_sizes[-1], run_sizes)
        results[name]["wall_s"] = time.perf_counter() - t0
        print(f"{name}: {results[name]['wall_s']:.1f} s", file=sys.stderr)
    machine = machine_info() | {"gtsam": version("gtsam"), "filterpy": version("filterpy"), "scipy": version("scipy")}
    out = {"benchmark": "fusion", "machine": machine,
           "setup": {"imu_rate_hz": IMU_RATE, "fix_rate_hz": FIX_RATE, "fix_sigma_m": FIX_SIGMA, "imu": "industrial",
                     "timing_window_fixes": WINDOW, "fixed_lag_s": 10.0, "factorization": "QR"},
           "results": results}
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(out, indent=2))
    print_table(results)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
