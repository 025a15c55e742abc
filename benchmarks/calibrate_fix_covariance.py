"""Is the localizer's fix covariance honest? Fix error vs truth against the stated covariance.

Frames are rendered by sim's camera (the closed-loop default camera, 640x480, 60 deg) over flat
Autzen and Vienna with its DEM, 100-200 m above the ground, roll/pitch up to 8 deg, any heading,
effects `mild` and `harsh`; the prior is off by N(0, 5 m) horizontally, N(0, 2 m) vertically and
N(0, 2 deg) in heading. Each fix's normalised error squared (NEES) d' Σ⁻¹ d, d = fix - true
camera centre, is computed for the stated Σ = k P + f² I (P the PnP Jacobian covariance) over a
grid of inflation k and floor f, in 3-D (3 dof, 95 % χ² bound 7.81) and horizontally (2 dof,
5.99). Consistent: mean NEES ≈ dof and at most 10 % of fixes beyond the 95 % bound.

    python benchmarks/calibrate_fix_covariance.py --json runs/bench/fix_cov.json [--frames 30]

Result (seed 0; sift and orb 30 poses per map x effects = 120 frames, aliked-lightglue 6 = 24
frames (CPU-bound); 2-core Xeon shared with other jobs, torch 1 thread). No fix was a gross
(> 20 m) outlier. NEES mean / share beyond the 95 % bound, 3-D then horizontal:

    matcher           fixes  err_h med  old k=4, f=0.5           calibrated (k, f)  3-D          horiz.
    sift                118     0.12 m  0.12 / 0 %  0.11 / 0 %   (1.0, 0.1)         1.60 / 1 %   1.31 / 3 %
    orb                 117     0.36 m  0.42 / 0 %  0.38 / 0 %   (2.0, 0.1)         2.05 / 0 %   1.53 / 3 %
    aliked-lightglue     23     0.16 m  0.21 / 0 %  0.15 / 0 %   (2.0, 0.1)         2.28 / 0 %   1.22 / 0 %

The old values made every fix ~10-25x less certain (in variance) than it is. The PnP Jacobian
alone (f = 0) is over-confident for SIFT even at k = 4 (mean 6.5, 19 % beyond): SIFT's errors
(~0.1 m on map-rendered frames) are below what the residual spread predicts only down to a
~0.1 m floor; so the floor carries SIFT and the inflation carries ORB. The most confident
grid point per matcher (sift (0.5, 0.1): 2.09 / 1.79) was over-confident in one group
(autzen/harsh: horizontal 3.21, 18 % beyond), so the defaults are the most confident values
for which every (map, effects) group stays within 10 % beyond the bound (worst: sift
autzen/harsh 2.28 / 1.98, orb vienna/harsh 2.27 / 1.81, 7 % beyond). One setting for all would
be (2.0, 0.1), conservative for SIFT; the matchers differ by ~2x, hence the per-matcher table
`matcher.localizer.FIX_COV_CALIBRATION`. Frames here come from the map itself: no
georeferencing error is in them (a real map's error belongs in `sigma_floor_m`).
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from benchmarks.machine import machine_info, write_json  # noqa: E402

CHI2_95 = {2: 5.991, 3: 7.815}
INFLATIONS = (0.25, 0.5, 1.0, 1.5, 2.0, 3.0, 4.0)
FLOORS = (0.0, 0.1, 0.2, 0.3, 0.5)
MAPS = ("autzen", "vienna")
EFFECTS = ("mild", "harsh")
GROSS_M = 20.0  # a fix farther than this from truth is a false match, counted apart


@dataclass(frozen=True)
class FixSample:
    """One fix: its error vs the true camera centre (NED, m) and the raw PnP covariance."""

    matcher: str
    map_name: str
    effects: str
    error: np.ndarray
    pnp_cov: np.ndarray


def collect(matcher_name: str, frames: int, seed: int, maps=MAPS, effects=EFFECTS, log=None) -> tuple[list[FixSample], int]:
    """Render `frames` poses per map and effects preset, localize them, return the fixes (with
    P recovered from the stated covariance of the current defaults) and the number of frames."""
    import matcher
    from matcher import Localizer, LocalizerConfig, NavPrior
    from nav.camera import PinholeCamera
    from nav.maps import load_map
    from nav.messages import AbsoluteFix
    from nav.rng import rng_for
    from nav.rotation import quat_from_euler
    from sim.camera import CameraConfig, CameraRenderer
    from sim.effects import effects_preset

    m = matcher.load(matcher_name)
    cfg = LocalizerConfig()
    loc = Localizer(m, cfg)
    k, f = loc.cov_inflation, loc.sigma_floor_m
    cam = PinholeCamera()
    out: list[FixSample] = []
    n = 0
    for map_name in maps:
        ortho = load_map(map_name)
        n0, n1, e0, e1 = ortho.bounds_ne
        for fx in effects:
            renderer = CameraRenderer(ortho, cam, CameraConfig(effects=effects_preset(fx)), seed=seed)
            for i in range(frames):
                rng = rng_for(seed, f"fixcov/{map_name}/{fx}/{i}")
                agl = rng.uniform(100.0, 200.0)
                margin = 0.6 * agl + 30.0
                north, east = rng.uniform(n0 + margin, n1 - margin), rng.uniform(e0 + margin, e1 - margin)
                pos = np.array([north, east, float(ortho.ground_down(north, east)) - agl])
                rpy = (rng.uniform(-1, 1) * math.radians(8), rng.uniform(-1, 1) * math.radians(8),
                       rng.uniform(-math.pi, math.pi))
                rendered = renderer.render(pos, quat_from_euler(*rpy), float(i))
                off = np.r_[rng.normal(0, 5.0, 2), rng.normal(0, 2.0)]
                prior = NavPrior(pos + off, quat_from_euler(rpy[0], rpy[1], rpy[2] + rng.normal(0, math.radians(2))),
                                 np.diag([64.0, 64.0, 9.0]), math.radians(4.0))
                fix = loc.localize(rendered.frame, cam, prior, ortho)
                n += 1
                if isinstance(fix, AbsoluteFix):
                    p = (fix.cov_position - np.eye(3) * f**2) / k
                    out.append(FixSample(matcher_name, map_name, fx, fix.position_ned - rendered.pose.position_ned, p))
            if log:
                log(f"{matcher_name} {map_name} {fx}: {sum(s.map_name == map_name and s.effects == fx for s in out)}/{frames} fixes")
    return out, n


def nees(samples: list[FixSample], k: float, f: float, horizontal: bool = False) -> np.ndarray:
    """Per-fix NEES of the samples under Σ = k P + f² I (3-D, or north/east only)."""
    idx = slice(0, 2) if horizontal else slice(0, 3)
    vals = []
    for s in samples:
        d = s.error[idx]
        cov = k * s.pnp_cov[idx, idx] + np.eye(len(d)) * f**2
        vals.append(float(d @ np.linalg.solve(cov, d)))
    return np.asarray(vals)


def consistency(samples: list[FixSample], k: float, f: float) -> dict:
    """Mean / median NEES and the share beyond the 95 % χ² bound, 3-D and horizontal."""
    res = {}
    for key, horiz, dof in (("3d", False, 3), ("h", True, 2)):
        e = nees(samples, k, f, horiz)
        res[key] = {"mean": float(e.mean()) if len(e) else None, "median": float(np.median(e)) if len(e) else None,
                    "beyond95": float((e > CHI2_95[dof]).mean()) if len(e) else None}
    return res


def split_gross(samples: list[FixSample]) -> tuple[list[FixSample], int]:
    good = [s for s in samples if np.linalg.norm(s.error) < GROSS_M]
    return good, len(samples) - len(good)


def best_calibration(samples: list[FixSample]) -> tuple[float, float]:
    """The most confident (k, f) on the grid that is still consistent: 3-D mean NEES ≤ 3,
    horizontal mean ≤ 2, and at most 10 % beyond the 95 % bound in both."""
    ok = []
    for k in INFLATIONS:
        for f in FLOORS:
            c = consistency(samples, k, f)
            if c["3d"]["mean"] <= 3.0 and c["h"]["mean"] <= 2.0 and c["3d"]["beyond95"] <= 0.10 and c["h"]["beyond95"] <= 0.10:
                ok.append((c["3d"]["mean"], k, f))
    if not ok:
        return INFLATIONS[-1], FLOORS[-1]
    _, k, f = max(ok)
    return k, f


def table(rows: list[dict]) -> str:
    head = f"{'matcher':30s} {'k':>5s} {'floor':>5s} {'fixes':>6s} {'gross':>5s} {'err_h_med':>9s} " \
           f"{'NEES3 mean':>10s} {'med':>5s} {'>95%':>5s} {'NEESh mean':>10s} {'med':>5s} {'>95%':>5s}"
    lines = [head, "-" * len(head)]
    for r in rows:
        c = r["consistency"]
        lines.append(f"{r['matcher']:30s} {r['k']:5.2f} {r['floor']:5.2f} {r['fixes']:6d} {r['gross']:5d} "
                     f"{r['err_h_median_m']:9.2f} {c['3d']['mean']:10.2f} {c['3d']['median']:5.2f} "
                     f"{c['3d']['beyond95']:5.0%} {c['h']['mean']:10.2f} {c['h']['median']:5.2f} {c['h']['beyond95']:5.0%}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", type=Path, help="write results here")
    ap.add_argument("--matchers", default="sift,orb,aliked-lightglue")
    ap.add_argument("--frames", type=int, default=30, help="poses per map and effects preset")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    a = ap.parse_args(argv)
    import torch

    torch.set_num_threads(a.threads)
    from matcher.localizer import UNCALIBRATED_FIX_COV, LocalizerConfig

    log = lambda msg: print(msg, file=sys.stderr)  # noqa: E731
    rows, per_matcher = [], {}
    everything = []
    for name in [n for n in a.matchers.split(",") if n]:
        t0 = time.perf_counter()
        samples, frames = collect(name, a.frames, a.seed, log=log)
        good, gross = split_gross(samples)
        everything += good
        k1, f1 = best_calibration(good)
        per_matcher[name] = {"best_k": k1, "best_floor": f1, "frames": frames, "seconds": time.perf_counter() - t0}
        err_h = float(np.median([np.linalg.norm(s.error[:2]) for s in good])) if good else float("nan")
        for label, (k, f) in (("old", UNCALIBRATED_FIX_COV), ("default", LocalizerConfig().fix_cov_terms(name)),
                              ("grid best", (k1, f1))):
            rows.append({"matcher": f"{name} ({label})", "k": k, "floor": f, "fixes": len(good), "gross": gross,
                         "err_h_median_m": err_h, "consistency": consistency(good, k, f)})
        k_def, f_def = LocalizerConfig().fix_cov_terms(name)
        for map_name in MAPS:
            for fx in EFFECTS:
                part = [s for s in good if s.map_name == map_name and s.effects == fx]
                if part:
                    rows.append({"matcher": f"  {map_name}/{fx} (default)", "k": k_def, "floor": f_def, "fixes": len(part),
                                 "gross": sum(s.map_name == map_name and s.effects == fx for s in samples) - len(part),
                                 "err_h_median_m": float(np.median([np.linalg.norm(s.error[:2]) for s in part])),
                                 "consistency": consistency(part, k_def, f_def)})
        grid = {f"k={k},f={f}": consistency(good, k, f) for k in INFLATIONS for f in FLOORS}
        per_matcher[name]["grid"] = grid
        per_matcher[name]["samples"] = [{"map": s.map_name, "effects": s.effects, "error_ned": s.error.tolist(),
                                         "pnp_cov": s.pnp_cov.tolist()} for s in samples]
    k_all, f_all = best_calibration(everything)
    rows.append({"matcher": "all (best)", "k": k_all, "floor": f_all, "fixes": len(everything), "gross": 0,
                 "err_h_median_m": float(np.median([np.linalg.norm(s.error[:2]) for s in everything])),
                 "consistency": consistency(everything, k_all, f_all)})
    result = {"rows": rows, "per_matcher": per_matcher, "group_best": {"k": k_all, "floor": f_all},
              "settings": {"frames": a.frames, "seed": a.seed, "maps": MAPS, "effects": EFFECTS, "gross_m": GROSS_M},
              "machine": machine_info()}
    result["table"] = table(rows)
    print(result["table"])
    if a.json:
        write_json(a.json, result)
    return result


if __name__ == "__main__":
    main()
