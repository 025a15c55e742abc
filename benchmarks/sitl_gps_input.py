"""ArduPilot on orthonav's GPS_INPUT: the real ArduCopter (SITL, GPS1_TYPE 14) with nothing but
what `MavlinkBridge(autopilot="ardupilot")` sends, fed with SITL's own truth at 10 Hz of its
boot clock: when the 3D fix shows, when EKF3 uses it, whether it arms, how far its position is
from the truth in a hover, and how the GPS_INPUT stream kept its pace
(`orthonav.logs.sitl.gps_input_flight`). Needs a SITL build ($ORTHONAV_SITL_DIR, else
shared/sitl beside the repository); exits with status 2 when none is found.

    python -m benchmarks.sitl_gps_input --json benchmarks/results/sitl_gps_input.json
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
from pathlib import Path

from benchmarks.machine import machine_info, write_json
from orthonav.logs import sitl

DEFAULTS = {"speedup": 2.0, "hover_s": 10.0, "altitude_m": 10.0}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", type=Path, required=True, help="where to write the results")
    ap.add_argument("--speedup", type=float, default=DEFAULTS["speedup"], help="SITL's --speedup (simulated s per wall s)")
    ap.add_argument("--hover-s", type=float, default=DEFAULTS["hover_s"], help="hover time, simulated s")
    ap.add_argument("--altitude-m", type=float, default=DEFAULTS["altitude_m"], help="take-off altitude above home, m")
    args = ap.parse_args(argv)
    install = sitl.find_sitl()
    if install is None:
        print(f"error: ArduPilot SITL not found: set {sitl.SITL_DIR_ENV} to a folder with arducopter, copter.parm and gps_mav.parm "
              f"(looked in {', '.join(map(str, sitl.sitl_search_dirs()))})", file=sys.stderr)
        return 2
    if not (install.directory / "gps_mav.parm").is_file():
        print(f"error: ArduPilot SITL found in {install.directory} but without gps_mav.parm (GPS1_TYPE 14)", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory(prefix="orthonav-sitl-gps-input-") as tmp:
        flight = sitl.gps_input_flight(Path(tmp) / "sitl", speedup=args.speedup, install=install, hover_s=args.hover_s,
                                       altitude_m=args.altitude_m)
    figures = dataclasses.asdict(flight) | {"fix_delay_s": flight.fix_delay_s, "using_gps_delay_s": flight.using_gps_delay_s,
                                            "landed_delay_s": flight.landed_delay_s}
    settings = {"speedup": args.speedup, "hover_s": args.hover_s, "altitude_m": args.altitude_m, "gps_hz": flight.gps_hz,
                "model": "quad", "sitl_binary": install.binary.name}
    cmd = ["python -m benchmarks.sitl_gps_input"]
    cmd += [f"--{k.replace('_', '-')} {v:g}" for k, v in settings.items() if k in DEFAULTS and v != DEFAULTS[k]]
    write_json(args.json, {"benchmark": "sitl_gps_input", "machine": machine_info(), "sitl_commit": install.commit,
                           "command": " ".join([*cmd, "--json", str(args.json)]), "settings": settings, "figures": figures})
    print(f"{flight.firmware}: 3D fix {flight.fix_delay_s:.1f} s and EKF3 using GPS {flight.using_gps_delay_s:.1f} s after the first "
          f"GPS_INPUT, hover max {flight.hover_err_max_m} m from the truth, landed {flight.landed_delay_s:.1f} s after it; "
          f"wall {flight.wall_s:.0f} s")
    print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
