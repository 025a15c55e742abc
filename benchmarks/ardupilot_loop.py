"""ArduPilot in the loop: the shipped `ardupilot_plane_denied` flown twice on the same seed, once
by the real ArduPlane (SITL, our JSBSim its physics, the racetrack its AUTO mission, our GPS then
our LiteSAM-aided estimate its GPS_INPUT) and once by orthonav's built-in autopilot, so the two
stand side by side: whether the mission completed GPS-denied, ArduPilot's own EKF error against
the truth over the denial, our estimate's error, fixes, and real-time factor. Needs a SITL build
($ORTHONAV_SITL_DIR, else shared/sitl beside the repository); exits with status 2 when none is found.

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

SCENARIO = "ardupilot_plane_denied"
DEFAULTS = {"duration_s": 300.0, "seed": 0}
KEYS = ("status", "reason", "duration_s", "rmse_h_m", "max_err_h_m", "cep95_m", "nees_h_mean", "frames", "fixes_accepted",
        "realtime_factor", "wall_s", "matcher", "estimator")
AUTOPILOT_KEYS = ("firmware", "sitl_commit", "fix_path", "hold_s", "handed_over_at_s", "events", "gps_input", "params", "mission",
                  "ekf_rmse_h_m", "ekf_max_h_m", "ekf_rmse_h_denied_m", "ekf_max_h_denied_m", "ekf_samples_denied",
                  "ekf_flag_changes")
_TEXTS = re.compile(r"GPS|EKF3|rm|irspeed|Mission: 1 |LOITER|failsafe", re.IGNORECASE)  # the STATUSTEXTs worth keeping


def case(name: str, overrides: list[str], out: Path) -> dict:
    """Fly the scenario with `overrides`; the figures the page shows."""
    s = load_scenario(SCENARIO, overrides)
    m = compute_metrics(run(s, out))
    row = {"case": name, "overrides": overrides, **{k: m[k] for k in KEYS},
           "dead_reckoning_rmse_h_m": m["dead_reckoning"]["rmse_h_m"]}
    a = m.get("autopilot")
    if a is not None:
        row["autopilot"] = {k: a[k] for k in AUTOPILOT_KEYS} | {"statustexts": [t for t in a["statustexts"] if _TEXTS.search(t)]}
    return row


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", type=Path, required=True, help="where to write the results")
    ap.add_argument("--duration-s", type=float, default=DEFAULTS["duration_s"], help="simulated seconds of each flight")
    ap.add_argument("--seed", type=int, default=DEFAULTS["seed"])
    args = ap.parse_args(argv)
    install = sitl.find_sitl("arduplane", "plane-jsbsim.parm")
    if install is None:
        print(f"error: ArduPilot SITL not found: set {sitl.SITL_DIR_ENV} to a folder with arduplane and plane-jsbsim.parm "
              f"(looked in {', '.join(map(str, sitl.sitl_search_dirs()))})", file=sys.stderr)
        return 2
    common = [f"duration_s={args.duration_s}", f"seed={args.seed}", "record.camera_every_n=0"]
    rows = []
    with tempfile.TemporaryDirectory(prefix="orthonav-ardupilot-loop-") as tmp:
        for name, extra in (("ardupilot", []), ("builtin", ['autopilot.kind="builtin"'])):
            rows.append(case(name, common + extra, Path(tmp) / name))
            r = rows[-1]
            ekf = r.get("autopilot", {}).get("ekf_rmse_h_denied_m")
            print(f"{name}: {r['status']}, RMSE_h {r['rmse_h_m']:.2f} m (ArduPilot's EKF {ekf if ekf is None else round(ekf, 2)} m), "
                  f"{r['realtime_factor']:.2f}x real time")
    settings = {"scenario": SCENARIO, "duration_s": args.duration_s, "seed": args.seed, "sitl_binary": install.binary.name}
    cmd = ["python -m benchmarks.ardupilot_loop"]
    cmd += [f"--{k.replace('_', '-')} {v:g}" for k, v in settings.items() if k in DEFAULTS and v != DEFAULTS[k]]
    write_json(args.json, {"benchmark": "ardupilot_loop", "machine": machine_info(), "sitl_commit": install.commit,
                           "command": " ".join([*cmd, "--json", str(args.json)]), "settings": settings, "cases": rows})
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
