"""A scenario flown whole, as a user runs it, its metrics kept as a closed-loop flight figure.

`orthonav run NAME --out OUT --set ...` in a child process (exactly the user's command), then
OUT/metrics.json with the command, the machine record (and what else was running: a timing
means nothing without it) and the LiteSAM weights' sha256: the `closed_loop_*.json` that
docs/benchmarks/closed_loop.md and the README read.

    python -m benchmarks.fly_scenario kidnapped --out runs/kid --set matcher.name=litesam \\
        --set matcher.input_size=256 --set matcher.localizer.rotation_hypotheses=12 \\
        --load "alone on the machine" --json benchmarks/results/closed_loop_kidnapped_litesam256.json
"""

from __future__ import annotations

import argparse
import json
import shlex
import subprocess
import sys
from pathlib import Path

from benchmarks.machine import machine_info, write_json


def orthonav_command(scenario: str, out: Path, overrides: list[str]) -> list[str]:
    """The `orthonav run` words for this flight (overwriting an earlier one in `out`)."""
    return ["orthonav", "run", scenario, "--out", str(out), "--overwrite", *[w for o in overrides for w in ("--set", o)]]


def flight_record(metrics: dict, command: list[str], load: str) -> dict:
    """metrics.json with what it was measured by and on."""
    rec = {**metrics, "command": shlex.join(command), "machine": {**machine_info(), "load": load}}
    if metrics.get("matcher") == "litesam":
        from orthonav.matcher.litesam import DEFAULT_WEIGHTS  # torch: only for a LiteSAM flight
        from orthonav.matcher.litesam.weights import file_sha256
        rec["litesam_weights_sha256"] = file_sha256(DEFAULT_WEIGHTS)
    return rec


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("scenario", help="shipped scenario name or TOML path")
    ap.add_argument("--out", type=Path, required=True, help="the run's folder (replaced)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], help="scenario override key=value")
    ap.add_argument("--load", default="alone on the machine", help="what else ran on the machine meanwhile")
    ap.add_argument("--json", type=Path, required=True, help="write the flight's figures and machine record here")
    args = ap.parse_args(argv)

    command = orthonav_command(args.scenario, args.out, args.overrides)
    exe = Path(sys.executable).with_name("orthonav")
    code = subprocess.call([str(exe), *command[1:]])
    metrics_path = args.out / "metrics.json"
    if not metrics_path.is_file():
        print(f"fly_scenario: {shlex.join(command)} exited {code} and wrote no {metrics_path}", file=sys.stderr)
        return code or 1
    metrics = json.loads(metrics_path.read_text(encoding="utf-8"))
    write_json(args.json, flight_record(metrics, command, args.load))
    print(f"{args.scenario}: {metrics['status']}, RMSE_h {metrics['rmse_h_m']:.2f} m, "
          f"converged at {metrics.get('converged_at_s')} s, {metrics['realtime_factor']:.2f}x real time -> {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
