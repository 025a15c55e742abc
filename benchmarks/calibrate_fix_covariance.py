"""Is the localizer's fix covariance honest? Fix error vs truth against the stated covariance.

Frames are rendered by sim's camera (the closed-loop default camera, 640x480, 60 deg) over flat
Autzen and Vienna with its DEM, 100-200 m above the ground, roll/pitch up to 8 deg, any heading,
effects `mild` and `harsh`; the prior is off by N(0, 5 m) horizontally, N(0, 2 m) vertically and
N(0, 2 deg) in heading. Each fix's normalised error squared (NEES) d' Σ⁻¹ d, d = fix - true
camera centre, is computed for the stated Σ = k P + f² I (P the PnP Jacobian covariance) over a
grid of inflation k and floor f, in 3-D (3 dof, 95 % χ² bound 7.81) and horizontally (2 dof,
5.99). Consistent: mean NEES ≈ dof and at most 10 % of fixes beyond the 95 % bound.

    python -m benchmarks.calibrate_fix_covariance --json runs/bench/fix_cov.json [--frames 30]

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

Correlation time (`FIX_CORRELATION_TIME_S`, localizer step 6). The estimators fuse fixes as
independent; consecutive fixes are not. Measured two ways, with the correlation factor off:
the pooled lag-1 autocorrelation ρ₁ of the σ-normalised errors (all axes, about zero, so an
error shared along a stretch counts), τ = -dt / ln ρ₁ at dt = 1 s.

- closed loop (`CLOSED_LOOP_RUNS`: demo seeds 1 and 2, fixedwing_denied_10min 240 s seed 1;
  the accepted fixes, the errors the estimator actually fuses): the calibration.
- open-loop legs (`--tracks` per map and effects, `--track-frames` frames at 25 m/s and 1 Hz,
  alternately straight and a 180 m-radius turn, prior = truth + N(0, 0.3 m)): a diagnostic.

    python -m benchmarks.calibrate_fix_covariance --matchers sift --correlation-only --tracks 8

Result (seed 0, 2-core machine shared with a training job; SIFT 4.8 min, ORB 2.6 min):

    matcher                pairs   ρ₁ (ρ₂, ρ₃)          ρ₁ per run / group          τ
    sift closed loop         409   0.28 (0.18, 0.09)    demo 0.52, 0.45; fw 0.10    0.79 s
    sift open-loop legs      284   0.04 (0.09, 0.01)    0.04, 0.03, 0.07, 0.03      0.31 s
    orb closed loop          411   0.20 (0.17, 0.11)    demo 0.30, 0.28; fw 0.13    0.62 s
    orb open-loop legs       279   0.04 (0.06, 0.10)    0.18, 0.08, -0.13, 0.06     0.31 s

Random legs over the maps are nearly uncorrelated, the shipped racetrack is not (most in its
turns, ~19 deg bank, where the demo's fixes put the camera ~0.1 m high for tens of seconds):
the shared error depends on the ground and pose along the route, so τ comes from the closed loop.
With τ = 0.79 s (factor 1.78 at 1 Hz) the demo's (seed 0, not used here) position NEES goes
from 6.26 to 3.92 (RMSE 0.156 -> 0.154 m); fixedwing 240 s seed 0 from 2.85 to 2.18 (0.125 ->
0.131 m); ORB (τ = 0.62 s), demo seed 0: 4.84 -> 2.75 (0.248 -> 0.201 m). ALIKED+LightGlue is
not measured yet and uses the largest measured τ.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from benchmarks.machine import machine_info, write_json

CHI2_95 = {2: 5.991, 3: 7.815}
INFLATIONS = (0.25, 0.5, 1.0, 1.5, 2.0, 3.0, 4.0)
FLOORS = (0.0, 0.1, 0.2, 0.3, 0.5)
MAPS = ("autzen", "vienna")
EFFECTS = ("mild", "harsh")
GROSS_M = 20.0  # a fix farther than this from truth is a false match, counted apart
# Closed-loop flights the correlation time is measured on (the shipped SIFT racetracks; demo
# seeds other than the one its figures and tests use, the 10-min scenario cut to 240 s).
CLOSED_LOOP_RUNS = (("demo", ("seed=1",)), ("demo", ("seed=2",)), ("fixedwing_denied_10min", ("duration_s=240", "seed=1")))
SEQ_SPEED_MPS = 25.0  # frame sequences (correlation time): the J3Cub's closed-loop cruise
SEQ_DT_S = 1.0  # the closed-loop camera rate, 1 Hz
SEQ_TURN_RADIUS_M = 180.0  # the shipped racetracks' turns: bank ≈ 19 deg at 25 m/s
SEQ_PRIOR_SIGMA_M = 0.3  # closed-loop prior: the estimate tracks the truth within tenths of a metre


@dataclass(frozen=True)
class FixSample:
    """One fix: its error vs the true camera centre (NED, m) and the raw PnP covariance."""

    matcher: str
    map_name: str
    effects: str
    error: np.ndarray
    pnp_cov: np.ndarray


def _renderers(maps, effects, cam, seed: int):
    """(map name, map, effects preset, renderer) for every map x effects preset: the frames
    both calibrations localize come from these."""
    from orthonav.nav.maps import load_map
    from orthonav.sim.camera import CameraConfig, CameraRenderer
    from orthonav.sim.effects import effects_preset

    for map_name in maps:
        ortho = load_map(map_name)
        for fx in effects:
            yield map_name, ortho, fx, CameraRenderer(ortho, cam, CameraConfig(effects=effects_preset(fx)), seed=seed)


def collect(matcher_name: str, frames: int, seed: int, maps=MAPS, effects=EFFECTS, log=None) -> tuple[list[FixSample], int]:
    """Render `frames` poses per map and effects preset, localize them, return the fixes (with
    P recovered from the stated covariance of the current defaults) and the number of frames."""
    from orthonav import matcher
    from orthonav.matcher import Localizer, LocalizerConfig, NavPrior
    from orthonav.nav.camera import PinholeCamera
    from orthonav.nav.messages import AbsoluteFix
    from orthonav.nav.rng import rng_for
    from orthonav.nav.rotation import quat_from_euler

    m = matcher.load(matcher_name)
    cfg = LocalizerConfig(fix_correlation_time_s=0.0)  # independent poses, not a sequence
    loc = Localizer(m, cfg)
    k, f = loc.cov_inflation, loc.sigma_floor_m
    cam = PinholeCamera()
    out: list[FixSample] = []
    n = 0
    for map_name, ortho, fx, renderer in _renderers(maps, effects, cam, seed):
        n0, n1, e0, e1 = ortho.bounds_ne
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


def collect_sequences(matcher_name: str, tracks: int, frames: int, seed: int, maps=MAPS, effects=EFFECTS,
                      log=None) -> list[list[np.ndarray | None]]:
    """Fly `tracks` legs per map and effects preset the way the closed loop flies (SEQ_SPEED_MPS,
    one frame every SEQ_DT_S, 100-200 m AGL): every other leg straight, the rest a coordinated
    turn of radius SEQ_TURN_RADIUS_M (bank ≈ 20 deg: attitude-dependent errors persist through a
    turn), plus per-frame attitude jitter; each frame is localized around a closed-loop-like
    prior (truth + N(0, SEQ_PRIOR_SIGMA_M) per frame). Returns, per leg, each frame's error
    normalised per axis by the stated single-fix σ (None where there was no fix or a gross one)."""
    from orthonav import matcher
    from orthonav.matcher import Localizer, LocalizerConfig, NavPrior
    from orthonav.nav.camera import PinholeCamera
    from orthonav.nav.messages import AbsoluteFix
    from orthonav.nav.rng import rng_for
    from orthonav.nav.rotation import quat_from_euler

    loc = Localizer(matcher.load(matcher_name), LocalizerConfig(fix_correlation_time_s=0.0))  # the raw σ
    cam = PinholeCamera()
    out: list[list[np.ndarray | None]] = []
    for map_name, ortho, fx, renderer in _renderers(maps, effects, cam, seed):
        n0, n1, e0, e1 = ortho.bounds_ne
        for i in range(tracks):
            rng = rng_for(seed, f"fixcov.seq/{map_name}/{fx}/{i}")
            agl = rng.uniform(100.0, 200.0)
            rate = 0.0 if i % 2 == 0 else float(rng.choice([-1.0, 1.0])) * SEQ_SPEED_MPS / SEQ_TURN_RADIUS_M
            bank = math.atan(SEQ_SPEED_MPS * rate / 9.80665)
            pitch = rng.uniform(-1, 1) * math.radians(3)
            ne, yaw = _leg(frames, rate, rng.uniform(-math.pi, math.pi))
            # keep the leg's footprints on the map where it is large enough (else centre it)
            margin = 0.6 * agl + 30.0 + np.abs(ne).max(axis=0)
            lo, hi = np.array([n0, e0]) + margin, np.array([n1, e1]) - margin
            ne = ne + np.where(lo < hi, lo + rng.uniform(0, 1, 2) * (hi - lo), (lo + hi) / 2)
            track: list[np.ndarray | None] = []
            for j in range(frames):
                pos = np.array([ne[j, 0], ne[j, 1], float(ortho.ground_down(*ne[j])) - agl])
                jit = rng.normal(0, math.radians(0.5), 3)
                att = quat_from_euler(bank + jit[0], pitch + jit[1], yaw[j] + jit[2])
                rendered = renderer.render(pos, att, j * SEQ_DT_S)
                off = rng.normal(0, SEQ_PRIOR_SIGMA_M, 3)
                prior = NavPrior(pos + off, att, np.eye(3) * SEQ_PRIOR_SIGMA_M**2, math.radians(1.0))
                fix = loc.localize(rendered.frame, cam, prior, ortho)
                err = fix.position_ned - rendered.pose.position_ned if isinstance(fix, AbsoluteFix) else None
                ok = err is not None and np.linalg.norm(err) < GROSS_M
                track.append(err / np.sqrt(np.diag(fix.cov_position)) if ok else None)
            out.append(track)
        if log:
            made = sum(z is not None for tr in out[-tracks:] for z in tr)
            log(f"{matcher_name} {map_name} {fx} sequences: {made}/{tracks * frames} fixes")
    return out


def _leg(frames: int, rate: float, yaw0: float) -> tuple[np.ndarray, np.ndarray]:
    """North/east (centred on the leg's middle) and heading of each frame on a leg flown at
    SEQ_SPEED_MPS with constant turn `rate` (rad/s) from heading `yaw0`."""
    t = np.arange(frames) * SEQ_DT_S
    yaw = yaw0 + rate * t
    if abs(rate) < 1e-9:
        ne = SEQ_SPEED_MPS * t[:, None] * [math.cos(yaw0), math.sin(yaw0)]
    else:
        r = SEQ_SPEED_MPS / rate
        ne = r * np.c_[np.sin(yaw) - math.sin(yaw0), math.cos(yaw0) - np.cos(yaw)]
    return ne - (ne.max(axis=0) + ne.min(axis=0)) / 2, yaw


def autocorrelation(tracks: list[list[np.ndarray | None]], lag: int) -> tuple[float, int]:
    """Pooled autocorrelation of the normalised errors (all axes) between fixes `lag` frames
    apart on the same track, about zero (a bias shared along a track is part of the correlation)
    and the number of pairs."""
    num = a2 = b2 = 0.0
    pairs = 0
    for tr in tracks:
        for a, b in zip(tr[:-lag], tr[lag:]):
            if a is not None and b is not None:
                num += float(a @ b)
                a2 += float(a @ a)
                b2 += float(b @ b)
                pairs += 1
    return (num / math.sqrt(a2 * b2) if pairs else float("nan")), pairs


def correlation_time(rho1: float, dt: float | None = None) -> float:
    """τ of a first-order Gauss-Markov error with lag-1 autocorrelation `rho1` at `dt` (0 when
    consecutive errors are uncorrelated or anti-correlated)."""
    dt = SEQ_DT_S if dt is None else dt
    if not rho1 > 0.0:
        return 0.0
    return -dt / math.log(min(rho1, 0.999))


def closed_loop_tracks(matcher_name: str, runs=CLOSED_LOOP_RUNS, log=None) -> list[list[np.ndarray | None]]:
    """Fly each (scenario, overrides) of `runs` closed loop with `matcher_name` and the
    correlation off (the raw σ) and return, per run, the accepted fixes' errors vs the true
    camera centre normalised per axis by their stated σ, one slot per camera frame (None: no
    accepted fix). These are the errors the estimator actually fuses."""
    from orthonav.scenarios.loader import load_scenario
    from orthonav.scenarios.runner import run

    out = []
    for name, overrides in runs:
        sc = load_scenario(name, [*overrides, f"matcher.name={matcher_name}", "matcher.localizer.fix_correlation_time_s=0"])
        r = run(sc)
        dt = 1.0 / sc.camera.rate_hz
        track: list[np.ndarray | None] = [None] * (int(round(r.t_end / dt)) + 1)
        for f in r.fixes:
            err = f.position - f.truth
            if f.outcome == "accepted" and np.linalg.norm(err) < GROSS_M:
                track[int(round(f.t / dt))] = err / np.sqrt(np.diag(f.cov))
        out.append(track)
        if log:
            log(f"{matcher_name} closed loop {name} {' '.join(overrides)}: {sum(z is not None for z in track)} accepted fixes")
    return out


def correlation_summary(tracks: list[list[np.ndarray | None]], per_group: int) -> dict:
    """Lag 1-3 autocorrelation over all tracks, lag 1 per (map, effects) group (`per_group`
    consecutive tracks each) and τ from the pooled lag 1."""
    rho, pairs = zip(*(autocorrelation(tracks, lag) for lag in (1, 2, 3)))
    groups = [autocorrelation(tracks[i:i + per_group], 1)[0] for i in range(0, len(tracks), per_group)]
    return {"rho": list(rho), "pairs": list(pairs), "rho1_groups": groups, "tau_s": correlation_time(rho[0])}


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
    ap.add_argument("--tracks", type=int, default=4, help="frame sequences per map and effects preset (correlation time)")
    ap.add_argument("--track-frames", type=int, default=10, help="frames per sequence")
    ap.add_argument("--correlation-only", action="store_true", help="measure only the correlation time")
    a = ap.parse_args(argv)
    import torch

    torch.set_num_threads(a.threads)
    from orthonav.matcher.localizer import UNCALIBRATED_FIX_COV, LocalizerConfig

    log = lambda msg: print(msg, file=sys.stderr)  # noqa: E731
    rows, per_matcher = [], {}
    everything = []
    for name in [n for n in a.matchers.split(",") if n]:
        t0 = time.perf_counter()
        corr = {"open_loop": correlation_summary(collect_sequences(name, a.tracks, a.track_frames, a.seed, log=log), a.tracks),
                "closed_loop": correlation_summary(closed_loop_tracks(name, log=log), 1)}
        corr["tau_s"] = corr["closed_loop"]["tau_s"]
        for label, c in (("open-loop legs", corr["open_loop"]), ("closed loop", corr["closed_loop"])):
            print(f"{name} {label}: lag-1..3 autocorrelation {[round(r, 2) for r in c['rho']]} ({c['pairs'][0]} pairs), "
                  f"lag 1 per group {[round(r, 2) for r in c['rho1_groups']]} -> tau {c['tau_s']:.2f} s")
        if a.correlation_only:
            per_matcher[name] = {"correlation": corr, "seconds": time.perf_counter() - t0}
            continue
        samples, frames = collect(name, a.frames, a.seed, log=log)
        good, gross = split_gross(samples)
        everything += good
        k1, f1 = best_calibration(good)
        per_matcher[name] = {"best_k": k1, "best_floor": f1, "frames": frames, "correlation": corr,
                             "seconds": time.perf_counter() - t0}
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
    if a.correlation_only or not everything:
        result = {"per_matcher": per_matcher, "settings": vars(a) | {"json": str(a.json)}, "machine": machine_info()}
        if a.json:
            write_json(a.json, result)
        return result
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
