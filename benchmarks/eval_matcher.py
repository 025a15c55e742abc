"""Matcher evaluation table: LiteSAM (full / opt), ALIKED+LightGlue, SIFT and ORB on the same
held-out orthophoto pairs (sim effects), the real WHU-CD cross-date pairs when present, and
the localizer's success rate within 5 m on rendered frames. Same code as `orthonav eval-matcher`.

    python -m benchmarks.eval_matcher --json runs/bench/eval_matcher.json [--pairs 100] [--threads 2]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from benchmarks.machine import machine_info, write_json
from benchmarks.options import add_matcher_options, matcher_names
from orthonav.scenarios.matcher_eval import run_eval


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", type=Path, help="write results here")
    add_matcher_options(ap, pairs=100)
    ap.add_argument("--no-crossdate", action="store_true")
    ap.add_argument("--crossdate-dir", type=Path, default=None, help="real two-date pairs (default: $ORTHONAV_CROSSDATE_DIR)")
    ap.add_argument("--localizer-frames", type=int, default=20)
    ap.add_argument("--crossdate-warps", type=int, default=5, help="homographies per real pair")
    a = ap.parse_args(argv)
    names = matcher_names(a)
    result = run_eval(names, pairs=a.pairs, size=a.size, seed=a.seed, crossdate=not a.no_crossdate,
                      crossdate_dir=a.crossdate_dir, localizer_frames=a.localizer_frames, threads=a.threads,
                      weights=a.weights, crossdate_warps=a.crossdate_warps, log=lambda m: print(m, file=sys.stderr))
    result["machine"] = machine_info()
    print(result["table"])
    if a.json:
        write_json(a.json, result)
    return result


if __name__ == "__main__":
    main()
