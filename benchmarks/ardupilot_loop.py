"""ArduPilot in the loop: the shipped `ardupilot_plane_denied` (ArduPlane, the J3Cub racetrack
over Autzen) and `ardupilot_copter_denied` (ArduCopter, the F450's square over Vienna), each
flown on the same seed by the real ArduPilot (SITL, our JSBSim its physics, the route its AUTO
mission, our GPS then our LiteSAM-aided estimate its navigation input) and by orthonav's
built-in autopilot, and the copter once more with the estimate reaching EKF3 as ExternalNav
(ODOMETRY) instead of GPS_INPUT: whether the mission completed GPS-denied, ArduPilot's own EKF
error against the truth over the denial, our estimate's error, fixes, and real-time factor.
Needs SITL builds ($ORTHONAV_SITL_DIR, else shared/sitl beside the repository); exits with
status 2 when one is missing.

    python -m benchmarks.ardupilot_loop --json benchmarks/results/ardupilot_loop.json
"""

from __future__ import annotations

import argparse
import re
import sys
import tempfile
from pathlib import Path

from benchmarks.machine import machine_info, write_json
from orthonav.logs import sitl
from orthonav.scenarios.loader import load_scenario
from orthonav.scenarios.report import compute_metrics
from orthonav.scenarios.runner import run

# (scenario, case, overrides): each scenario's ArduPilot case first, the built-in autopilot last
CASES = (
    ("ardupilot_plane_denied", "ardupilot", []),
    ("ardupilot_plane_denied", "builtin", ['autopilot.kind="builtin"']),
    ("ardupilot_copter_denied", "ardupilot", []),
    ("ardupilot_copter_denied", "ardupilot external_nav", ['autopilot.fix_path="external_nav"']),
    ("ardupilot_copter_denied", "builtin", ['autopilot.kind="builtin"']),
)
BUILDS = {"ardupilot_plane_denied": ("arduplane", "plane-jsbsim.parm"), "ardupilot_copter_denied": ("arducopter", "copter.parm")}
DEFAULTS = {"duration_s": 300.0, "seed": 0}
KEYS = ("status", "reason", "duration_s", "rmse_h_m", "max_err_h_m", "cep95_m", "nees_h_mean", "frames", "fixes_accepted",
        "realtime_factor", "wall_s", "matcher", "estimator")
AUTOPILOT_KEYS = ("vehicle", "firmware", "sitl_commit", "fix_path", "hold_s", "handed_over_at_s", "hand_over", "events", "gps_input",
                  "params", "mission", "ekf_rmse_h_m", "ekf_max_h_m", "ekf_rmse_h_denied_m", "ekf_max_h_denied_m",
                  "ekf_samples_denied", "ekf_flag_changes")
_TEXTS = re.compile(r"GPS|EKF3|rm|VisOdom|Mission: 1 |Takeoff|failsafe", re.IGNORECASE)  # the STATUSTEXTs worth keeping


def case(scenario: str, name: str, overrides: list[str], out: Path) -> dict:
    """Fly `scenario` with `overrides`; the figures the page shows."""
    s = load_scenario(scenario, overrides)
    m = compute_metrics(run(s, out))
    row = {"scenario": scenario, "case": name, "overrides": overrides, **{k: m[k] for k in KEYS},
           "dead_reckoning_rmse_h_m": m["dead_reckoning"]["rmse_h_m"]}
    a = m.get("autopilot")
    if a is not None:
        row["autopilot"] = {k: a.get(k) for k in AUTOPILOT_KEYS} | {"statustexts": [t for t in a["statustexts"] if _TEXTS.search(t)]}
    return row


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", type=Path, required=True, help="where to write the results")
    ap.add_argument("--duration-s", type=float, default=DEFAULTS["duration_s"], help="simulated seconds of each flight")
    ap.add_argument("--seed", type=int, default=DEFAULTS["seed"])
    args = ap.parse_args(argv)
    installs = {name: sitl.find_sitl(*build) for name, build in BUILDS.items()}
    missing = [f"{BUILDS[n][0]} and {BUILDS[n][1]}" for n, i in installs.items() if i is None]
    if missing:
        print(f"error: ArduPilot SITL not found: set {sitl.SITL_DIR_ENV} to a folder with {'; '.join(missing)} "
              f"(looked in {', '.join(map(str, sitl.sitl_search_dirs()))})", file=sys.stderr)
        return 2
    common = [f"duration_s={args.duration_s}", f"seed={args.seed}", "record.camera_every_n=0"]
    rows = []
    with tempfile.TemporaryDirectory(prefix="orthonav-ardupilot-loop-") as tmp:
        for i, (scenario, name, extra) in enumerate(CASES):
            rows.append(case(scenario, name, common + extra, Path(tmp) / str(i)))
            r = rows[-1]
            ekf = r.get("autopilot", {}).get("ekf_rmse_h_denied_m")
            print(f"{scenario} {name}: {r['status']} {r['reason']}, RMSE_h {r['rmse_h_m']} m (ArduPilot's EKF {ekf} m), "
                  f"{r['realtime_factor']:.2f}x real time")
    commits = {i.commit for i in installs.values()}
    settings = {"scenarios": list(BUILDS), "duration_s": args.duration_s, "seed": args.seed}
    cmd = ["python -m benchmarks.ardupilot_loop"]
    cmd += [f"--{k.replace('_', '-')} {v:g}" for k, v in settings.items() if k in DEFAULTS and v != DEFAULTS[k]]
    write_json(args.json, {"benchmark": "ardupilot_loop", "machine": machine_info(),
                           "sitl_commit": commits.pop() if len(commits) == 1 else None,
                           "command": " ".join([*cmd, "--json", str(args.json)]), "settings": settings, "cases": rows})
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
