"""A candidate LiteSAM (weights not shipped) on the pairs of the matcher evaluation: the same held-out
pairs and real cross-date pairs as benchmarks/results/eval_matcher.json (its settings are read
from there), so each column compares with the shipped weights and the baselines as they stand.
The weights' sidecar (its training recipe, steps, pairs seen, wall time and hardware) goes into
the results, since the file itself is not kept.

    python -m benchmarks.eval_candidate --weights W.safetensors --name NAME --json benchmarks/results/eval_candidate_NAME.json
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from benchmarks.machine import machine_info, write_json
from orthonav.scenarios.matcher_eval import run_eval

REFERENCE = Path("benchmarks/results/eval_matcher.json")
SIDECAR_KEYS = ("sha256", "step", "pairs_seen", "wall_h", "sessions", "lineage", "training_config")


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--weights", type=Path, required=True, help="the candidate's safetensors (its .json sidecar beside it)")
    ap.add_argument("--name", required=True, help="what the candidate is (its training config's name)")
    ap.add_argument("--json", type=Path, required=True)
    ap.add_argument("--threads", type=int, default=None)
    a = ap.parse_args(argv)
    root = Path(__file__).resolve().parents[1]
    settings = json.loads((root / REFERENCE).read_text())["settings"]
    sidecar_path = a.weights.with_suffix(".json")
    if not sidecar_path.is_file():
        ap.error(f"{sidecar_path}: the weights' sidecar is missing (export the checkpoint with `orthonav export-matcher`)")
    sidecar = json.loads(sidecar_path.read_text())
    result = run_eval(["litesam"], pairs=int(settings["pairs"]), size=int(settings["size"]), seed=int(settings["seed"]),
                      localizer_frames=int(settings["localizer_frames"]), threads=a.threads, weights=str(a.weights),
                      crossdate_warps=int(settings.get("crossdate_warps", 1)),
                      log=lambda m: print(m, file=sys.stderr))
    result["candidate"] = {"name": a.name, "reference": str(REFERENCE), **{k: sidecar.get(k) for k in SIDECAR_KEYS}}
    result["machine"] = machine_info()
    print(result["table"])
    write_json(a.json, result)
    return result


if __name__ == "__main__":
    main()
