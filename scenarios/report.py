"""What a run leaves behind: metrics.json, report.md with plots, estimate.tum/truth.tum and flight.rrd.

Every figure comes from `nav.metrics` (unaligned, in the local NED frame). The headline
figures are scored over the GPS-denied epochs (or the whole run when nothing is denied), on
the estimates sampled at `record.rate_hz`; `dead_reckoning` holds the same figures for the
IMU+baro+heading twin of the same flight (GPS while available, never a fix). Fix figures
(`fix_accept_rate`, `hit_rate_30m`, `rmse_at_30m`) count the camera frames captured in the
scored epochs. `converged_at_s` is the first time after which the horizontal error of the
estimate stays below `CONVERGED_ERROR_M` for the rest of the run (whole run, not only the scored
epochs: a kidnapped start is judged from take-off; null if it never settles), and
`rmse_h_after_convergence_m` the RMSE over the scored epochs from then on. Relocalization
figures count the camera frames that were relocalization attempts (the estimator asked for one,
or the localizer searched), the fixes they made and those the estimator accepted.
`heading` holds the estimate's heading error (RMSE, max, NEES of yaw: 1 dof) over the scored
epochs and the compass bias state against the simulated bias: its error at the end, and, with
a denial, `BIAS_SETTLE_S` after the first denial starts and its largest error from then on.
Plots use matplotlib's Agg backend; the rerun recording is written headless when rerun-sdk is
installed.
"""

from __future__ import annotations

import json
import math
from collections import Counter
from pathlib import Path

import numpy as np

from orthonav.logs.tum import TumTrajectory, write_tum
from orthonav.nav.errors import MetricsError
from orthonav.nav.metrics import chi2_band, denial_growth, error_stats, hit_rate, nees, reconvergence_time
from orthonav.nav.rotation import wrap_angle
from orthonav.scenarios.runner import STAGES, RunResult

HIT_RADIUS_M = 30.0
CONVERGED_ERROR_M = 10.0  # "fix-level accuracy": well above a fix's metre, far below a search's region
# Keys whose values depend on the machine, not on the scenario and seed.
BIAS_SETTLE_S = 60.0  # the compass bias is judged this long after the denial starts
TIMING_KEYS = ("realtime_factor", "wall_s", "setup_s", "stage_seconds", "stage_share", "matcher_ms_median")


def in_windows(t: np.ndarray, windows: list[tuple[float, float]]) -> np.ndarray:
    inside = np.zeros(len(t), bool)
    for t0, t1 in windows:
        inside |= (t >= t0) & (t < t1)
    return inside


def _finite_rows(a: np.ndarray) -> np.ndarray:
    return np.isfinite(a).all(axis=tuple(range(1, a.ndim)))  # rows of any shape, none at all included


def error_figures(est: np.ndarray, cov: np.ndarray, truth: np.ndarray, mask: np.ndarray) -> dict:
    """The error figures of one estimate over `mask` (None when there is nothing to score)."""
    keys = ("rmse_h_m", "rmse_3d_m", "cep50_m", "cep95_m", "max_err_h_m", "final_err_h_m")
    nees_keys = {"nees_pos_mean": slice(0, 3), "nees_h_mean": slice(0, 2), "nees_v_mean": slice(2, 3)}
    m = mask & _finite_rows(est) & _finite_rows(cov)
    if not m.any():
        return dict.fromkeys((*keys, *nees_keys))
    s = error_stats(est[m], truth[m])
    out = dict(zip(keys, (s.rmse_h, s.rmse_3d, s.cep50, s.cep95, s.max_h, s.final_h)))
    e = est[m] - truth[m]
    for key, axes in nees_keys.items():  # 3-D, horizontal (2 dof) and vertical (1 dof) consistency
        try:
            out[key] = float(np.mean(nees(e[:, axes], cov[m][:, axes, axes])))
        except MetricsError:  # a covariance that is not positive definite: no consistency figure
            out[key] = None
    return out


def converged_at(r: RunResult, threshold_m: float = CONVERGED_ERROR_M) -> float | None:
    """Scenario time from which the horizontal error stays below `threshold_m` to the end of
    the record (epochs without an estimate count as not converged); None if it never does."""
    ok = _finite_rows(r.estimate)
    if not ok.any() or not ok[-1]:
        return None
    missing = np.nonzero(~ok)[0]
    start = int(missing[-1]) + 1 if len(missing) else 0  # after the last epoch without an estimate
    t, est, truth = r.t[start:], r.estimate[start:], r.truth[start:]
    since = reconvergence_time(t, est, truth, float(t[0]), threshold_m)
    return None if since is None else float(t[0] + since)


def relocalization_figures(r: RunResult) -> dict:
    """Relocalization attempts, the fixes they made, and those the estimator accepted."""
    attempts = [f for f in r.frames if f.relocalization]
    return {"relocalizations": len(attempts), "relocalization_fixes": sum(not f.reason for f in attempts),
            "relocalization_successes": sum(f.relocalization and f.outcome == "accepted" for f in r.fixes),
            "relocalization_outcomes": dict(sorted(Counter(f.reason or "fix" for f in attempts).items()))}


def heading_figures(r: RunResult, mask: np.ndarray) -> dict:
    """The estimate's heading over `mask` and the compass bias state (see the module docstring)."""
    h = r.heading
    if not h:
        return {}
    deg = math.degrees
    err, sig = h["yaw_error"], h["yaw_sigma"]
    m = mask & np.isfinite(err) & np.isfinite(sig) & (sig > 0)
    out: dict = dict.fromkeys(("yaw_rmse_deg", "yaw_max_error_deg", "yaw_nees_mean"))
    if m.any():
        out.update(yaw_rmse_deg=deg(float(np.sqrt(np.mean(err[m] ** 2)))), yaw_max_error_deg=deg(float(np.abs(err[m]).max())),
                   yaw_nees_mean=float(np.mean((err[m] / sig[m]) ** 2)))
    bias_err = np.abs(wrap_angle(h["bias"] - h["bias_true"]))
    ok = np.isfinite(bias_err)
    out["bias_true_deg_end"] = deg(float(h["bias_true"][-1])) if len(bias_err) else None
    out["bias_error_deg_end"] = deg(float(bias_err[ok][-1])) if ok.any() else None
    out["bias_error_deg_after_settle"] = out["bias_error_max_deg_after_settle"] = None
    if r.denial:
        late = ok & (r.t >= r.denial[0][0] + BIAS_SETTLE_S)
        if late.any():
            out["bias_error_deg_after_settle"] = deg(float(bias_err[late][0]))
            out["bias_error_max_deg_after_settle"] = deg(float(bias_err[late].max()))
    out["bias_settle_s"] = BIAS_SETTLE_S
    out["restarts"] = dict(r.heading_widenings)
    return out


def scored_mask(r: RunResult) -> tuple[np.ndarray, str]:
    if r.denial:
        return in_windows(r.t, r.denial), "gps_denied"
    return np.ones(len(r.t), bool), "whole_run"


def compute_metrics(r: RunResult) -> dict:
    """metrics.json (see the module docstring for what each figure covers)."""
    s = r.scenario
    mask, scored = scored_mask(r)
    main = error_figures(r.estimate, r.estimate_cov, r.truth, mask)
    converged = converged_at(r)
    dr = error_figures(r.dead_reckoning, r.dead_reckoning_cov, r.truth, mask)
    dr["growth_rate_mps"] = None  # least-squares slope of the error over the first denial window
    first = in_windows(r.t, r.denial[:1]) & _finite_rows(r.dead_reckoning) if r.denial else np.zeros(0, bool)
    if first.sum() >= 2:
        dr["growth_rate_mps"] = denial_growth(r.t[first], r.dead_reckoning[first], r.truth[first],
                                              r.denial[0]).growth_rate_mps

    frame_t = np.array([f.t for f in r.frames])
    frames_scored = int(in_windows(frame_t, r.denial).sum()) if r.denial else len(r.frames)
    fixes = [f for f in r.fixes if (not r.denial or in_windows(np.array([f.t]), r.denial)[0])]
    accepted = [f for f in fixes if f.outcome == "accepted"]
    hits = hit_rate(np.array([f.position for f in fixes]), np.array([f.truth for f in fixes]), HIT_RADIUS_M) if fixes else None
    nis = [f.nis for f in accepted if f.nis is not None]
    matcher_s = [f.localize_s for f in r.frames if f.reason not in ("no_prior", "no_frame")]
    loop = max(r.wall_s, 1e-12)
    out = {
        "scenario": s.name, "seed": s.seed, "status": r.status, "reason": r.reason,
        **({"warnings": list(r.warnings)} if r.warnings else {}),
        "duration_s": r.t_end, "scenario_duration_s": s.duration_s, "scored_over": scored,
        "n_epochs": int(mask.sum()), "fix_source": s.fix_source.kind,
        "matcher": s.matcher.registry_name if s.fix_source.kind == "matcher" else None,
        "estimator": s.estimator.name, "autopilot_on_estimate_from_s": r.on_estimate_from,
        **main,
        "converged_at_s": converged, "converged_error_m": CONVERGED_ERROR_M,
        "rmse_h_after_convergence_m": error_figures(r.estimate, r.estimate_cov, r.truth, mask & (r.t >= converged))["rmse_h_m"]
        if converged is not None else None,
        "nis_fix_mean": float(np.mean(nis)) if nis else None,
        "frames": frames_scored, "fixes_made": len(fixes), "fixes_accepted": len(accepted),
        "fix_accept_rate": len(accepted) / frames_scored if frames_scored else None,
        "hit_rate_30m": hits.rate if hits is not None else None,
        "rmse_at_30m": hits.rmse_hits_m if hits is not None else None,
        "dead_reckoning": dr,
        "frame_outcomes": dict(sorted(Counter(f.reason or "fix" for f in r.frames).items())),
        "fix_outcomes": dict(sorted(Counter(f.outcome.split(":")[0] for f in r.fixes).items())),
        "faults_injected": dict(sorted(Counter(f.fault for f in r.frames if f.fault).items())),
        **relocalization_figures(r),
        "heading": heading_figures(r, mask),
        "estimator_log": r.estimator_log,
        "counts": dict(sorted(r.counts.items())),  # a fixed order: a replay writes the same bytes
        "realtime_factor": r.realtime_factor, "wall_s": r.wall_s, "setup_s": r.setup_s,
        "matcher_ms_median": float(np.median(matcher_s) * 1e3) if matcher_s else None,
        "stage_seconds": r.stage_seconds,
        "stage_share": {k: r.stage_seconds.get(k, 0.0) / loop for k in STAGES},
        "heights": "metres above the WGS84 ellipsoid (no geoid model)",
        **({"tum": tum} if (tum := tum_summary(r)) is not None else {}),
        **({"autopilot": r.autopilot} if r.autopilot is not None else {}),
    }
    return out


def deterministic(metrics: dict) -> dict:
    """The metrics without the machine-dependent timings (what must repeat for a seed)."""
    return {k: v for k, v in metrics.items() if k not in TIMING_KEYS}


# -- plots ------------------------------------------------------------------------------------------
def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _shade(ax, windows, label=True) -> None:
    for i, (t0, t1) in enumerate(windows):
        ax.axvspan(t0, t1, color="0.85", zorder=0, label="GPS denied" if (label and i == 0) else None)


def _sigma_h(cov: np.ndarray) -> np.ndarray:
    """1-sigma of the largest axis of each horizontal error ellipse."""
    out = np.full(len(cov), np.nan)
    ok = _finite_rows(cov)
    if ok.any():
        out[ok] = np.sqrt(np.clip(np.linalg.eigvalsh(cov[ok][:, :2, :2])[:, -1], 0.0, None))
    return out


def _error_panel(ax, t: np.ndarray, err: np.ndarray, cov: np.ndarray, windows) -> None:
    _shade(ax, windows)
    ax.plot(t, err, color="tab:red", lw=1.2, label="estimate: horizontal error")
    ax.plot(t, 3 * _sigma_h(cov), color="tab:red", lw=0.8, ls="--", label="estimate: 3σ (largest axis)")
    ax.set_ylabel("m")


def plot_error_series(t: np.ndarray, err: np.ndarray, cov: np.ndarray, windows, title: str, path: Path) -> None:
    """One panel: a horizontal error against time with the estimate's 3σ, denied windows shaded."""
    plt = _plt()
    fig, ax = plt.subplots(1, 1, figsize=(10, 4))
    _error_panel(ax, t, err, cov, windows)
    ax.set_title(title)
    ax.set_xlabel("t (s)")
    _save(plt, fig, (ax,), path)


def plot_errors(r: RunResult, path: Path) -> None:
    plt = _plt()
    err = np.linalg.norm((r.estimate - r.truth)[:, :2], axis=1)
    dr = np.linalg.norm((r.dead_reckoning - r.truth)[:, :2], axis=1)
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(10, 7), sharex=True)
    _error_panel(a1, r.t, err, r.estimate_cov, r.denial)
    rej = [f.t for f in r.fixes if f.outcome.startswith("rejected")]
    if rej:
        a1.plot(rej, np.zeros(len(rej)), "x", color="k", ms=4, label="fix rejected by the estimator")
    a1.set_title(f"{r.scenario.name}: horizontal position error ({r.status})")
    _shade(a2, r.denial)
    a2.semilogy(r.t, np.maximum(err, 1e-3), color="tab:red", lw=1.0, label="estimate (fixes)")
    a2.semilogy(r.t, np.maximum(dr, 1e-3), color="tab:orange", lw=1.0, label="dead reckoning (IMU+baro+heading)")
    a2.set_xlabel("t (s)")
    a2.set_ylabel("m (log)")
    _save(plt, fig, (a1, a2), path)


def _save(plt, fig, axes, path: Path) -> None:
    for ax in axes:
        ax.legend(loc="upper left", fontsize=8)
        ax.grid(alpha=0.3, which="both")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _map_view(ortho, max_px: int) -> tuple[int, np.ndarray]:
    """The coarsest pyramid level no larger than about `max_px` a side, and NE -> its pixels."""
    level = max(0, min(len(ortho.levels) - 1, math.ceil(math.log2(max(ortho.width_px, ortho.height_px) / max_px))))
    return level, ortho.level_transform(level) @ ortho.ne_to_pixel


def plot_track(r: RunResult, path: Path) -> None:
    """Truth, estimate, dead reckoning and fixes over the orthophoto (map pixels)."""
    plt = _plt()
    ortho = r.world.nav_map
    level, to_px = _map_view(ortho, 1600)

    def px(ne):
        return np.asarray(ne, float)[:, :2] @ to_px[:2, :2].T + to_px[:2, 2]

    fig, ax = plt.subplots(figsize=(9, 9))
    img = ortho.levels[level]
    ax.imshow(img)
    tracks = [(r.truth, "white", "truth", 1.8), (r.dead_reckoning, "tab:orange", "dead reckoning", 1.0),
              (r.estimate, "tab:red", "estimate", 1.2)]
    pts = []
    for data, color, label, lw in tracks:
        ok = _finite_rows(data)
        if ok.any():
            p = px(data[ok])
            pts.append(p)
            ax.plot(p[:, 0], p[:, 1], color=color, lw=lw, label=label)
    for outcome, color, marker in (("accepted", "cyan", "."), ("rejected", "magenta", "x"), ("pending", "yellow", ".")):
        sel = [f.position for f in r.fixes if f.outcome.startswith(outcome)]
        if sel:
            p = px(np.array(sel))
            ax.plot(p[:, 0], p[:, 1], marker, color=color, ms=4, ls="none", label=f"fix {outcome}")
    if pts:
        allp = np.vstack(pts)
        margin = 80.0 / ortho.level_gsd(level)
        lo, hi = allp.min(axis=0) - margin, allp.max(axis=0) + margin
        ax.set_xlim(max(lo[0], 0), min(hi[0], img.shape[1]))
        ax.set_ylim(min(hi[1], img.shape[0]), max(lo[1], 0))
    ax.set_title(f"{r.scenario.name} over {ortho.name} (map pixels at {ortho.level_gsd(level):.2f} m)")
    ax.legend(loc="lower right", fontsize=8)
    ax.set_xticks([])
    ax.set_yticks([])
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def plot_nees(r: RunResult, path: Path) -> None:
    plt = _plt()
    mask, _ = scored_mask(r)
    m = mask & _finite_rows(r.estimate) & _finite_rows(r.estimate_cov)
    fig, ax = plt.subplots(figsize=(10, 4))
    _shade(ax, r.denial)
    if m.any():
        try:
            v = nees(r.estimate[m] - r.truth[m], r.estimate_cov[m])
        except MetricsError:
            v = None
        if v is not None:
            lo, hi = chi2_band(1, 3, 0.95)
            ax.semilogy(r.t[m], v, lw=0.8, color="tab:blue", label="position NEES (3 dof)")
            ax.axhline(3.0, color="k", lw=0.8, label="expected (3)")
            ax.axhline(lo, color="k", lw=0.6, ls=":", label="95 % band of one epoch")
            ax.axhline(hi, color="k", lw=0.6, ls=":")
            ax.axhline(float(np.mean(v)), color="tab:blue", ls="--", lw=0.8, label=f"mean {np.mean(v):.2f}")
    ax.set_xlabel("t (s)")
    ax.set_title("Consistency of the estimate (scored epochs)")
    _save(plt, fig, (ax,), path)


# -- report.md --------------------------------------------------------------------------------------
def _fmt(v, digits: int = 2) -> str:
    if v is None:
        return "–"
    if isinstance(v, float):
        return f"{v:.{digits}f}"
    return str(v)


def _windows_text(windows: list[tuple[float, float]], duration_s: float) -> str:
    parts = [f"{a:.0f}–{'end' if b >= duration_s else f'{b:.0f}'} s" for a, b in windows]
    return ", ".join(parts) or "never"


def report_markdown(r: RunResult, metrics: dict, plots: dict[str, str]) -> str:
    s, d = r.scenario, metrics["dead_reckoning"]
    rows = [("horizontal RMSE (m)", "rmse_h_m"), ("3-D RMSE (m)", "rmse_3d_m"), ("CEP50 (m)", "cep50_m"),
            ("CEP95 (m)", "cep95_m"), ("max horizontal (m)", "max_err_h_m"), ("final horizontal (m)", "final_err_h_m"),
            ("position NEES mean (3 = consistent)", "nees_pos_mean"),
            ("horizontal NEES mean (2 = consistent)", "nees_h_mean"), ("vertical NEES mean (1 = consistent)", "nees_v_mean")]
    lines = [
        f"# {s.name}: {metrics['status']}", "",
        *([s.description, ""] if s.description else []),
        f"- status: **{metrics['status']}**" + (f" — {metrics['reason']}" if metrics["reason"] else ""),
        *(f"- warning: {w}" for w in metrics.get("warnings", [])),
        f"- flown {metrics['duration_s']:.1f} s of {s.duration_s:.0f} s; seed {s.seed}; map {s.map.name}; "
        f"{s.vehicle.aircraft}; fix source {metrics['fix_source']}"
        + (f" ({metrics['matcher']})" if metrics["matcher"] else "") + f"; estimator {s.estimator.name}",
        f"- GPS denied: {_windows_text(r.denial, s.duration_s)}; autopilot on the estimate "
        f"from {_fmt(metrics['autopilot_on_estimate_from_s'], 1)} s",
        f"- scored over: {metrics['scored_over']} ({metrics['n_epochs']} epochs at {s.record.rate_hz:g} Hz)",
        f"- real-time factor: **{metrics['realtime_factor']:.2f}×** ({metrics['wall_s']:.1f} s wall for the loop, "
        f"{metrics['setup_s']:.1f} s set-up)", "",
        "## Position error", "",
        "| figure | estimate | dead reckoning |", "|---|---|---|",
        *[f"| {label} | {_fmt(metrics[k])} | {_fmt(d[k])} |" for label, k in rows],
        f"| error growth in the first denial (m/s) | – | {_fmt(d['growth_rate_mps'], 3)} |", "",
        f"- converged (horizontal error below {metrics['converged_error_m']:g} m from then to the end): "
        + (f"**at {metrics['converged_at_s']:.1f} s**; horizontal RMSE from then on "
           f"{_fmt(metrics['rmse_h_after_convergence_m'])} m" if metrics["converged_at_s"] is not None else "**never**"), "",
        "## Fixes", "",
        f"- frames in the scored epochs: {metrics['frames']}; fixes made: {metrics['fixes_made']}; accepted by the "
        f"estimator: {metrics['fixes_accepted']} (accept rate {_fmt(metrics['fix_accept_rate'])})",
        f"- fixes within {HIT_RADIUS_M:.0f} m of the truth: {_fmt(metrics['hit_rate_30m'])}; their RMSE "
        f"{_fmt(metrics['rmse_at_30m'])} m; NIS mean of accepted fixes {_fmt(metrics['nis_fix_mean'])} (3 = consistent)",
        f"- frame outcomes (whole run): {metrics['frame_outcomes']}; injected faults: {metrics['faults_injected'] or 'none'}",
        f"- relocalization attempts (whole run): {metrics['relocalizations']}; fixes made: "
        f"{metrics['relocalization_fixes']}; accepted by the estimator: {metrics['relocalization_successes']}"
        + (f"; outcomes {metrics['relocalization_outcomes']}" if metrics["relocalizations"] else ""),
        f"- median localization time: {_fmt(metrics['matcher_ms_median'], 0)} ms", "",
        *autopilot_markdown(metrics.get("autopilot")),
        "## Where the time goes", "",
        "| stage | s | share of the loop |", "|---|---|---|",
        *[f"| {k} | {metrics['stage_seconds'][k]:.2f} | {100 * metrics['stage_share'][k]:.0f} % |" for k in STAGES], "",
        "## Plots", "",
        *[f"![{name}]({file})" for name, file in plots.items()], "",
        "Heights are metres above the WGS84 ellipsoid (no geoid model). Errors are unaligned, in the local NED "
        "frame; NEES uses the estimator's own position covariance.",
    ]
    if r.traceback:
        lines += ["", "## Traceback", "", "```", r.traceback.rstrip(), "```"]
    return "\n".join(lines) + "\n"


def autopilot_markdown(a: dict | None) -> list[str]:
    """The report's section on an autopilot in the loop (none for the built-in one)."""
    if not a:
        return []
    m = a["mission"]
    return [
        "## ArduPilot in the loop", "",
        f"- {a.get('vehicle', 'ArduPilot')} {a['firmware']} (SITL commit {a['sitl_commit'] or 'unknown'}); fixes reach it as "
        f"{a['fix_path']} (GPS_INPUT: {a['gps_input']['gps']} from the GPS receiver, {a['gps_input']['estimate']} from the "
        f"estimate in denial; ODOMETRY: {a['gps_input'].get('odometry', 0)} from the estimate)",
        f"- flying the aircraft from {_fmt(a['handed_over_at_s'], 1)} s ({a.get('hand_over', 'in AUTO')}); mission of {m['items']} items "
        f"({'a take-off, ' if m.get('takeoff') else ''}{m['laps']} lap{'' if m['laps'] == 1 else 's'} of {m['waypoints_per_lap']} "
        "waypoints, then a loiter): "
        f"{m['reached']} items reached, "
        + (f"**completed** at {m['completed_at_s']:.1f} s" + (" GPS-denied" if m["denied_completed"] else "")
           if m["completed"] else "**not completed**"),
        f"- ArduPilot's own EKF against the truth, horizontal: RMSE {_fmt(a['ekf_rmse_h_denied_m'])} m, max "
        f"{_fmt(a['ekf_max_h_denied_m'])} m over the denied part ({a['ekf_samples_denied']} samples); "
        f"{_fmt(a['ekf_rmse_h_m'])} m RMSE since it took over",
        "- EKF_STATUS_REPORT flag changes: " + (", ".join(f"{c['flags']} at {c['t']:g} s" for c in a["ekf_flag_changes"]) or "none"),
        "",
    ]


# -- rerun ------------------------------------------------------------------------------------------
def write_rerun(r: RunResult, path: Path) -> bool:
    """flight.rrd: the map image, the tracks and fixes in map pixels, the error time series and
    the camera thumbnails. False when rerun-sdk is not installed."""
    try:
        import rerun as rr
    except ImportError:
        return False
    ortho = r.world.nav_map
    level, to_px = _map_view(ortho, 2048)
    rec = rr.RecordingStream("orthonav", recording_id=f"{r.scenario.name}-{r.scenario.seed}")
    rec.save(path)
    rec.log("map/image", rr.Image(ortho.levels[level]), static=True)
    colors = {"truth": (255, 255, 255), "estimate": (230, 40, 40), "dead_reckoning": (255, 150, 0)}
    for name, data in (("truth", r.truth), ("estimate", r.estimate), ("dead_reckoning", r.dead_reckoning)):
        ok = _finite_rows(data)
        if ok.any():
            p = data[ok][:, :2] @ to_px[:2, :2].T + to_px[:2, 2]
            rec.log(f"map/{name}", rr.LineStrips2D([p], colors=[colors[name]]), static=True)
    if r.fixes:
        p = np.array([f.position[:2] for f in r.fixes]) @ to_px[:2, :2].T + to_px[:2, 2]
        c = [(0, 255, 255) if f.outcome == "accepted" else (255, 0, 255) for f in r.fixes]
        rec.log("map/fixes", rr.Points2D(p, colors=c, radii=2.0), static=True)
    for name, data in (("estimate", r.estimate), ("dead_reckoning", r.dead_reckoning)):
        err = np.linalg.norm((data - r.truth)[:, :2], axis=1)
        ok = np.isfinite(err)
        if ok.any():
            rec.send_columns(f"error_h/{name}", indexes=[rr.TimeColumn("sim_time", duration=r.t[ok])],
                             columns=rr.Scalars.columns(scalars=err[ok]))
    sig = 3 * _sigma_h(r.estimate_cov)
    ok = np.isfinite(sig)
    if ok.any():
        rec.send_columns("error_h/estimate_3sigma", indexes=[rr.TimeColumn("sim_time", duration=r.t[ok])],
                         columns=rr.Scalars.columns(scalars=sig[ok]))
    for t, img in r.thumbnails:
        rec.set_time("sim_time", duration=t)
        rec.log("camera", rr.Image(img))
    rec.flush()
    rec.disconnect()
    return True


def scored_epochs(r: RunResult) -> np.ndarray:
    """The epochs metrics.json's error figures average over: scored (`scored_mask`) with a finite estimate."""
    mask, _ = scored_mask(r)
    return mask & _finite_rows(r.estimate) & _finite_rows(r.estimate_cov)


def _tum_epochs(r: RunResult) -> np.ndarray | None:
    if r.truth_attitude is None or r.estimate_attitude is None:
        return None
    return scored_epochs(r) & _finite_rows(r.estimate_attitude)


def tum_summary(r: RunResult) -> dict | None:
    """What metrics.json says of estimate.tum/truth.tum (None for a run without attitudes)."""
    m = _tum_epochs(r)
    if m is None:
        return None
    return {"estimate": "estimate.tum", "truth": "truth.tum", "epochs": int(m.sum()), "scored_over": scored_mask(r)[1],
            "frame": "local NED (x north, y east, z down), m; s since scenario start",
            "rmse_h_m": "evo_ape tum truth.tum estimate.tum --project_to_plane xy"}


def write_tum_files(r: RunResult, out: Path) -> bool:
    """estimate.tum and truth.tum at exactly the epochs `rmse_h_m` is taken over (`scored_epochs`),
    so evo reproduces it; False for a run without attitudes."""
    m = _tum_epochs(r)
    if m is None:
        return False
    write_tum(out / "estimate.tum", TumTrajectory(r.t[m], r.estimate[m], r.estimate_attitude[m]))
    write_tum(out / "truth.tum", TumTrajectory(r.t[m], r.truth[m], r.truth_attitude[m]))
    return True


def write_metrics_json(metrics: dict, out: Path) -> None:
    """out/metrics.json, whole or not at all (a second Ctrl-C may end the process while the
    outputs are written)."""
    tmp = out / ".metrics.json.partial"
    tmp.write_text(json.dumps(metrics, indent=2, allow_nan=False, default=_json_default) + "\n")
    tmp.replace(out / "metrics.json")


def write_outputs(r: RunResult, out_dir: str | Path) -> dict:
    """metrics.json, report.md + PNG plots, estimate.tum/truth.tum and (with rerun-sdk)
    flight.rrd in `out_dir`; returns the metrics."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    metrics = compute_metrics(r)
    tum = write_tum_files(r, out)
    write_metrics_json(metrics, out)
    plots = {"horizontal error": "error.png", "track over the orthophoto": "track.png", "NEES": "nees.png"}
    if len(r.t):
        plot_errors(r, out / plots["horizontal error"])
        plot_track(r, out / plots["track over the orthophoto"])
        plot_nees(r, out / plots["NEES"])
    else:
        plots = {}
    if r.scenario.record.rerun and write_rerun(r, out / "flight.rrd"):
        plots_note = "flight.rrd"
    else:
        plots_note = None
    text = report_markdown(r, metrics, plots)
    files = ["metrics.json", "flight.mcap" if (out / "flight.mcap").is_file() else None, plots_note,
             *(("estimate.tum", "truth.tum") if tum else ())]
    text += "\nFiles: " + ", ".join(f"`{f}`" for f in files if f) + "\n"
    (out / "report.md").write_text(text)
    return metrics


def _json_default(v):
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    raise TypeError(f"metrics.json: cannot write a {type(v).__name__}")
