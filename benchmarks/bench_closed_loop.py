"""Closed-loop benchmark (issue 6): real-time factor of the whole loop and each stage's share.

Runs shipped scenarios (default: `fixedwing_denied_10min` cut to --duration, once per fix
source in --cases: the scenario's own matcher, then the oracle as the no-matcher floor), with
recording on, and reports simulated seconds per wall second plus the wall time of each stage
(sim = JSBSim + autopilot, sensors, render, matcher = localizer incl. the matcher, estimator,
dead_reckoning = the IMU+baro+heading twin, recording = MCAP). Target: >= 1.5x real time on
2 cores with LiteSAM at 1 Hz and the IMU at 200 Hz.

    python -m benchmarks.bench_closed_loop --json runs/bench/bench_closed_loop.json
    python -m benchmarks.bench_closed_loop --cases litesam --set matcher.weights='"random"'
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import gtsam  # noqa: F401  (imported so the machine record names its version)
import jsbsim  # noqa: F401

from benchmarks.machine import machine_info, write_json
from orthonav.scenarios.loader import load_scenario
from orthonav.scenarios.report import compute_metrics
from orthonav.scenarios.runner import STAGES, run

TARGET_RTF = 1.5
CASES = {  # case -> overrides on top of the scenario
    "scenario": [],
    "sift": ["fix_source.kind=matcher", "matcher.name=sift"],
    "litesam": ["fix_source.kind=matcher", "matcher.name=litesam", "matcher.num_threads=2"],
    "oracle": ["fix_source.kind=oracle"],
}


def bench_case(scenario: str, case: str, duration: float, extra: list[str]) -> dict:
    overrides = [f"duration_s={duration}", *CASES[case], *extra]
    s = load_scenario(scenario, overrides)
    with tempfile.TemporaryDirectory() as tmp:
        r = run(s, tmp)
    m = compute_metrics(r)
    return {
        "scenario": scenario, "case": case, "overrides": overrides, "status": m["status"], "sim_s": r.t_end,
        "wall_s": r.wall_s, "setup_s": r.setup_s, "realtime_factor": r.realtime_factor,
        "matcher": m["matcher"], "matcher_ms_median": m["matcher_ms_median"], "frames": len(r.frames),
        "stage_seconds": r.stage_seconds, "stage_share": m["stage_share"],
        "other_share": max(0.0, 1.0 - sum(m["stage_share"].values())),
        "rmse_h_m": m["rmse_h_m"], "dead_reckoning_rmse_h_m": m["dead_reckoning"]["rmse_h_m"],
        "fix_accept_rate": m["fix_accept_rate"],
    }


def print_table(rows: list[dict]) -> None:
    head = f"{'case':<9} {'matcher':<12} {'sim s':>6} {'wall s':>7} {'x real':>7} {'ms/fix':>7} " + " ".join(
        f"{k[:8]:>8}" for k in (*STAGES, "other"))
    print(head)
    for r in rows:
        shares = [r["stage_share"][k] for k in STAGES] + [r["other_share"]]
        ms = "–" if r["matcher_ms_median"] is None else f"{r['matcher_ms_median']:.0f}"
        print(f"{r['case']:<9} {str(r['matcher']):<12} {r['sim_s']:>6.0f} {r['wall_s']:>7.1f} {r['realtime_factor']:>7.2f} "
              f"{ms:>7} " + " ".join(f"{100 * x:>7.0f}%" for x in shares))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", type=Path, help="write results and machine info here")
    ap.add_argument("--scenario", default="fixedwing_denied_10min", help="shipped scenario name or TOML path")
    ap.add_argument("--duration", type=float, default=120.0, help="simulated seconds per case")
    ap.add_argument("--cases", nargs="+", default=["scenario", "oracle"], choices=sorted(CASES))
    ap.add_argument("--set", dest="extra", action="append", default=[], help="extra scenario override key=value")
    args = ap.parse_args(argv)

    rows = [bench_case(args.scenario, case, args.duration, args.extra) for case in args.cases]
    info = machine_info()
    print(f"machine: {info['cpu_model']}, {info['cpus_usable']} usable cores; scenario {args.scenario}, "
          f"{args.duration:.0f} s per case; stage shares of the loop's wall time")
    print_table(rows)
    for r in rows:
        if r["case"] != "oracle":
            verdict = "met" if r["realtime_factor"] >= TARGET_RTF else "MISSED"
            print(f"{r['case']} ({r['matcher']}): {r['realtime_factor']:.2f}x real time, target >= {TARGET_RTF}x: {verdict}")
    if args.json:
        write_json(args.json, {"benchmark": "closed_loop", "machine": info, "target_realtime_factor": TARGET_RTF,
                               "results": rows})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
