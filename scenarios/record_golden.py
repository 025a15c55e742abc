"""Re-record the golden flights in logs/flights/ (run when a change to them is intended).

    .venv/bin/python -m orthonav.scenarios.record_golden            # both flights
    .venv/bin/python -m orthonav.scenarios.record_golden multirotor # one

Each golden flight is a short GPS-denied run of a shipped scenario with the oracle fix source
(no rendering, no matcher: small and fast), no camera frames and no rerun file, recorded to
`logs/flights/<name>.mcap`, plus `<name>.golden.json`: the replayed metrics and the tolerance
each checked figure may drift by before tests/logs/test_golden_flights.py fails. The golden
figures are the *replay's* (which equal the live run's, checked here as it records).
"""

from __future__ import annotations

import json
import shutil
import sys
import tempfile
from pathlib import Path

FLIGHTS_DIR = Path(__file__).resolve().parents[1] / "logs" / "flights"  # a developer tool: run it in the checkout

# Small, GPS-denied, oracle fixes at 1 Hz: what each golden flight is.
COMMON = ['fix_source.kind="oracle"', "record.camera_every_n=0", "record.rerun=false"]
GOLDEN = {
    "fixedwing": ("fixedwing_denied_10min", ["duration_s=30", "gps_denial.windows=[[15.0, inf]]"]),
    "multirotor": ("multirotor_denied", ["duration_s=30", "gps_denial.windows=[[15.0, inf]]"]),
}

# Checked figures and how far each may drift (absolute, in its own unit). Replays are
# deterministic, so these only absorb platform float differences (BLAS, GTSAM builds); a
# change in the estimator's behaviour moves the figures far beyond them.
TOLERANCES = {
    "rmse_h_m": 0.02, "rmse_3d_m": 0.02, "cep50_m": 0.02, "cep95_m": 0.03, "max_err_h_m": 0.05,
    "final_err_h_m": 0.05, "nees_pos_mean": 0.05, "nees_h_mean": 0.05, "nees_v_mean": 0.05,
    "nis_fix_mean": 0.05, "fixes_accepted": 0, "fix_accept_rate": 0.0, "hit_rate_30m": 0.0,
    "dead_reckoning.rmse_h_m": 0.02, "dead_reckoning.final_err_h_m": 0.05,
}


def figure(metrics: dict, key: str):
    """A dotted key of metrics.json (e.g. dead_reckoning.rmse_h_m)."""
    value = metrics
    for part in key.split("."):
        value = value[part]
    return value


def record(name: str, flights_dir: Path = FLIGHTS_DIR) -> dict:
    """Fly, record and replay one golden flight; write its MCAP and golden JSON."""
    from orthonav.scenarios.loader import load_scenario
    from orthonav.scenarios.replay import replay
    from orthonav.scenarios.report import compute_metrics, deterministic
    from orthonav.scenarios.runner import run

    scenario_name, overrides = GOLDEN[name]
    sc = load_scenario(scenario_name, [*COMMON, *overrides])
    flights_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory() as tmp:
        live = compute_metrics(run(sc, tmp))
        mcap = flights_dir / f"{name}.mcap"
        shutil.copyfile(Path(tmp) / "flight.mcap", mcap)
    replayed = compute_metrics(replay(mcap))
    if json.dumps(deterministic(live), sort_keys=True) != json.dumps(deterministic(replayed), sort_keys=True):
        raise SystemExit(f"{name}: the replay does not reproduce the live run's metrics; not writing golden figures")
    golden = {
        "flight": mcap.name, "scenario": scenario_name, "overrides": [*COMMON, *overrides],
        "recorded_with": "python -m orthonav.scenarios.record_golden " + name,
        "status": replayed["status"],
        "tolerances": TOLERANCES,
        "metrics": {k: figure(replayed, k) for k in TOLERANCES},
    }
    (flights_dir / f"{name}.golden.json").write_text(json.dumps(golden, indent=2) + "\n")
    return golden


def main(argv: list[str]) -> None:
    names = argv or list(GOLDEN)
    unknown = [n for n in names if n not in GOLDEN]
    if unknown:
        raise SystemExit(f"unknown golden flight(s) {unknown}; expected some of {sorted(GOLDEN)}")
    for name in names:
        g = record(name)
        size = (FLIGHTS_DIR / g["flight"]).stat().st_size
        print(f"{name}: {g['flight']} ({size / 1e6:.2f} MB), {g['status']}, rmse_h {g['metrics']['rmse_h_m']:.3f} m")


if __name__ == "__main__":
    main(sys.argv[1:])
